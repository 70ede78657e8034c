//! Advisory exclusive locks that name their holder.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use crate::error::{io, FsError};

/// An exclusive advisory lock on a lock file, released when dropped (or when the process
/// dies: the OS drops it with the file handle, so a killed holder never leaves a stale lock).
/// The holder writes its pid into the file, and a second process that finds the lock taken
/// fails at once with [`FsError::Locked`] naming that pid. Only processes that take the same
/// lock are kept out: it guards valuerl's writers against each other.
#[derive(Debug)]
pub struct Lock {
    _file: File,
    path: PathBuf,
}

impl Lock {
    /// Takes the lock at `path` (created with its parent directories when missing) or fails
    /// at once when another process holds it.
    pub fn try_exclusive(path: &Path) -> Result<Lock, FsError> {
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(io("create directory", parent))?;
        }
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(path)
            .map_err(io("open lock", path))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let mut text = String::new();
                let _ = file.read_to_string(&mut text);
                let holder = match text.trim().parse::<u32>() {
                    Ok(pid) => format!(" (pid {pid})"),
                    Err(_) => String::new(),
                };
                return Err(FsError::Locked {
                    path: path.to_path_buf(),
                    holder,
                });
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(io("lock", path)(e)),
        }
        file.set_len(0)
            .and_then(|()| file.seek(SeekFrom::Start(0)))
            .and_then(|_| write!(file, "{}", std::process::id()))
            .map_err(io("write lock", path))?;
        Ok(Lock {
            _file: file,
            path: path.to_path_buf(),
        })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_holder_is_refused_with_the_first_ones_pid_until_release() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("run/.lock");
        let first = Lock::try_exclusive(&p).unwrap();
        let err = Lock::try_exclusive(&p).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, FsError::Locked { .. }), "{msg}");
        assert!(
            msg.contains(&format!("pid {}", std::process::id())),
            "{msg}"
        );
        assert!(msg.contains(".lock"), "{msg}");
        drop(first);
        Lock::try_exclusive(&p).unwrap();
    }
}
