//! Standard output that fails instead of panicking: `println!` panics when the reader has
//! gone (`valuerl metrics compute ... | head` closes the pipe), so the commands print through
//! [`outln!`] / [`out!`], which return the write error, and `main` ends quietly on a broken
//! pipe, as `head`'s other writers do.

/// Writes a formatted line to stdout; an `anyhow::Result<()>` for the caller's `?`.
macro_rules! outln {
    ($($arg:tt)*) => {
        $crate::stdout::write(format_args!("{}\n", format_args!($($arg)*)))
    };
}

/// Writes formatted text to stdout without a newline; an `anyhow::Result<()>`.
macro_rules! out {
    ($($arg:tt)*) => {
        $crate::stdout::write(format_args!($($arg)*))
    };
}

pub(crate) use {out, outln};

/// Write `args` to stdout and flush, so a closed pipe is seen here and not at exit.
pub(crate) fn write(args: std::fmt::Arguments<'_>) -> anyhow::Result<()> {
    use std::io::Write;
    let mut s = std::io::stdout().lock();
    s.write_fmt(args)
        .and_then(|()| s.flush())
        .map_err(|e| anyhow::Error::new(e).context("writing to stdout"))
}

/// Whether `e` is stdout's reader having gone (EPIPE) rather than a failure of the command.
pub(crate) fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}
