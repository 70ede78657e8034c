//! Durable files for valuerl. Every file a user keeps (a dataset's metadata and columns, a
//! checkpoint, a report) is written through this crate:
//!
//! - [`write`] / [`write_with`]: the bytes go to a uniquely named temporary file beside the
//!   target, which is fsynced, renamed over the target, and the directory fsynced, so a kill or
//!   a power cut leaves either the old file or the complete new one, never a mixture, and two
//!   processes never share a temporary name;
//! - [`StagedDir`]: a directory built under a temporary name and committed whole by one rename
//!   (every file and the directory fsynced first), for checkpoints and datasets;
//! - [`Lock`]: an advisory exclusive lock on a file beside the work, held for as long as the
//!   value lives; a second process fails at once with an error naming the holder's pid.
//!
//! Fault injection: with `VALUERL_FAULT_AFTER_OPS=N` in the environment the process aborts
//! just before its N-th durable operation (counted from 1 across the whole process), so tests
//! can kill a real `valuerl` process at every point where it touches its outputs.
//!
//! This crate must not know about datasets, tensors or any file format: it moves bytes and
//! directories.

mod atomic;
mod error;
mod fault;
mod lock;

pub use atomic::{
    copy_tree, remove_dir_all_durable, remove_leftovers, remove_leftovers_of, rename, sync_dir,
    write, write_with, StagedDir,
};
pub use error::FsError;
pub use lock::Lock;
