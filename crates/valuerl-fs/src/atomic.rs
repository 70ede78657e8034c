//! Atomic, durable writes of files and directories.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use crate::error::{io, FsError};
use crate::fault;

static COUNTER: AtomicU64 = AtomicU64::new(0);

/// `dir/.name.<kind>-<pid>-<n>`: a name beside `target` that no other process and no other
/// call of this process uses.
fn unique_beside(target: &Path, kind: &str) -> PathBuf {
    let name = target
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    parent_of(target).join(format!(".{name}.{kind}-{}-{n}", std::process::id()))
}

fn parent_of(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// The fixed name beside `dst` under which [`StagedDir::commit`] keeps the previous version
/// for the instant between its two renames.
fn previous_of(dst: &Path) -> PathBuf {
    let name = dst
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    parent_of(dst).join(format!(".{name}.previous"))
}

/// Flushes a directory's entries (a rename or a new file in it) to disk. A no-op where
/// directories cannot be opened (Windows).
pub fn sync_dir(dir: &Path) -> Result<(), FsError> {
    #[cfg(unix)]
    {
        File::open(dir)
            .and_then(|d| d.sync_all())
            .map_err(io("fsync directory", dir))?;
    }
    #[cfg(not(unix))]
    let _ = dir;
    Ok(())
}

/// Writes `bytes` to `path` atomically and durably (see the crate documentation).
pub fn write(path: &Path, bytes: &[u8]) -> Result<(), FsError> {
    write_with(path, |w| w.write_all(bytes).map_err(io("write", path)))
}

/// [`write`] with the content produced by `fill`, which writes into a buffered temporary
/// file (a parquet or safetensors writer can stream into it). When `fill` fails, nothing is
/// renamed and the temporary file is removed.
pub fn write_with<E: From<FsError>>(
    path: &Path,
    fill: impl FnOnce(&mut BufWriter<File>) -> Result<(), E>,
) -> Result<(), E> {
    fault::point();
    let tmp = unique_beside(path, "tmp");
    let result = (|| -> Result<(), E> {
        // Named by its target: the temporary name means nothing to the user.
        let file = File::create(&tmp).map_err(io("write", path))?;
        let mut w = BufWriter::new(file);
        fill(&mut w)?;
        let file = w.into_inner().map_err(|e| FsError::Io {
            op: "write",
            path: tmp.clone(),
            source: e.into_error(),
        })?;
        file.sync_all().map_err(io("fsync", &tmp))?;
        drop(file);
        std::fs::rename(&tmp, path).map_err(io("rename", path))?;
        sync_dir(parent_of(path))?;
        Ok(())
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Renames `from` to `to` and flushes both directories: the durable form of
/// [`std::fs::rename`] (atomic on one file system).
pub fn rename(from: &Path, to: &Path) -> Result<(), FsError> {
    fault::point();
    std::fs::rename(from, to).map_err(io("rename", from))?;
    sync_dir(parent_of(to))?;
    if parent_of(from) != parent_of(to) {
        sync_dir(parent_of(from))?;
    }
    Ok(())
}

/// Removes a directory tree and flushes its parent, so the removal survives a power cut.
/// A missing directory is fine.
pub fn remove_dir_all_durable(dir: &Path) -> Result<(), FsError> {
    if !dir.exists() {
        return Ok(());
    }
    fault::point();
    std::fs::remove_dir_all(dir).map_err(io("remove", dir))?;
    sync_dir(parent_of(dir))
}

/// Whether `name` is a temporary or staging name this crate makes (`.NAME.tmp-PID-N`,
/// `.NAME.staged-PID-N`), optionally only those of `of`.
fn is_leftover(name: &str, of: Option<&str>) -> bool {
    let Some(rest) = name.strip_prefix('.') else {
        return false;
    };
    ["tmp", "staged"].iter().any(|kind| {
        let marker = format!(".{kind}-");
        match rest.rfind(&marker) {
            Some(i) => of.is_none_or(|o| &rest[..i] == o),
            None => false,
        }
    })
}

fn remove_entry(path: &Path) -> Result<(), FsError> {
    if path.is_dir() {
        std::fs::remove_dir_all(path).map_err(io("remove", path))
    } else {
        std::fs::remove_file(path).map_err(io("remove", path))
    }
}

/// Removes the entries of `dir` that [`is_leftover`] recognises (of `of` only, when given).
fn remove_leftovers_in(dir: &Path, of: Option<&str>) -> Result<(), FsError> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(io("read directory", dir)(e)),
    };
    for entry in entries {
        let entry = entry.map_err(io("read directory", dir))?;
        if is_leftover(&entry.file_name().to_string_lossy(), of) {
            remove_entry(&entry.path())?;
        }
    }
    Ok(())
}

/// Removes the temporary files and staging directories that killed writers left directly in
/// `dir`. Call it only while holding the lock that guards every writer of `dir`.
pub fn remove_leftovers(dir: &Path) -> Result<(), FsError> {
    remove_leftovers_in(dir, None)
}

/// Removes the temporary files and staging directories that killed writers of `target` left
/// beside it (only `target`'s, not its neighbours'). Call it only while holding `target`'s
/// lock.
pub fn remove_leftovers_of(target: &Path) -> Result<(), FsError> {
    match target.file_name() {
        Some(name) => remove_leftovers_in(parent_of(target), Some(&name.to_string_lossy())),
        None => Ok(()),
    }
}

/// Every file and directory under `dir` (and `dir` itself) flushed to disk, deepest first.
fn sync_tree(dir: &Path) -> Result<(), FsError> {
    for entry in std::fs::read_dir(dir).map_err(io("read directory", dir))? {
        let entry = entry.map_err(io("read directory", dir))?;
        let path = entry.path();
        let kind = entry.file_type().map_err(io("stat", &path))?;
        if kind.is_dir() {
            sync_tree(&path)?;
        } else if kind.is_file() {
            File::open(&path)
                .and_then(|f| f.sync_all())
                .map_err(io("fsync", &path))?;
        }
    }
    sync_dir(dir)
}

/// Mirrors the tree `src` into the existing directory `dst`: directories created, files hard
/// linked (copied where linking fails).
/// Copies the directory tree `src` to `dst` (created with its parents; files already there
/// are overwritten), file by file. Not a durable operation: for working copies, such as a
/// dataset that a later step rewrites in place, or a test's fixture.
pub fn copy_tree(src: &Path, dst: &Path) -> Result<(), FsError> {
    std::fs::create_dir_all(dst).map_err(io("create directory", dst))?;
    for entry in std::fs::read_dir(src).map_err(io("read directory", src))? {
        let entry = entry.map_err(io("read directory", src))?;
        let from = entry.path();
        let to = dst.join(entry.file_name());
        if entry.file_type().map_err(io("stat", &from))?.is_dir() {
            copy_tree(&from, &to)?;
        } else {
            std::fs::copy(&from, &to).map_err(io("copy", &from))?;
        }
    }
    Ok(())
}

fn link_tree(src: &Path, dst: &Path) -> Result<(), FsError> {
    for entry in std::fs::read_dir(src).map_err(io("read directory", src))? {
        let entry = entry.map_err(io("read directory", src))?;
        let from = entry.path();
        let to = dst.join(entry.file_name());
        let kind = entry.file_type().map_err(io("stat", &from))?;
        if kind.is_dir() {
            std::fs::create_dir(&to).map_err(io("create directory", &to))?;
            link_tree(&from, &to)?;
        } else if kind.is_file() && std::fs::hard_link(&from, &to).is_err() {
            std::fs::copy(&from, &to).map_err(io("copy", &from))?;
        }
    }
    Ok(())
}

/// A directory built under a temporary name beside its destination and committed whole:
/// readers see the old directory or the complete new one. Dropped without [`commit`]
/// (an error, a panic), the temporary directory is removed.
///
/// [`commit`]: StagedDir::commit
#[derive(Debug)]
pub struct StagedDir {
    tmp: PathBuf,
    dst: PathBuf,
    committed: bool,
}

impl StagedDir {
    /// A new, empty staging directory for `dst` (its parent is created when missing).
    pub fn new(dst: &Path) -> Result<Self, FsError> {
        let parent = parent_of(dst);
        std::fs::create_dir_all(parent).map_err(io("create directory", parent))?;
        let tmp = unique_beside(dst, "staged");
        std::fs::create_dir(&tmp).map_err(io("create directory", &tmp))?;
        Ok(StagedDir {
            tmp,
            dst: dst.to_path_buf(),
            committed: false,
        })
    }

    /// A staging directory for rewriting `dst` in place: it starts as a copy of `dst` made of
    /// hard links (a real copy where the file system has none), so that only the files the
    /// caller replaces cost anything. Replace files with [`write`] (which renames over the link
    /// and never writes through it), so `dst` stays untouched until [`commit`].
    ///
    /// [`commit`]: StagedDir::commit
    pub fn linked_copy(dst: &Path) -> Result<Self, FsError> {
        let stage = StagedDir::new(dst)?;
        link_tree(dst, &stage.tmp)?;
        Ok(stage)
    }

    /// Where to write the directory's content.
    pub fn path(&self) -> &Path {
        &self.tmp
    }

    /// The destination.
    pub fn destination(&self) -> &Path {
        &self.dst
    }

    /// Flushes every file, then puts the directory in place. When `dst` exists it is first
    /// renamed to `.name.previous` beside it and removed after the new one is in place; a
    /// kill between the two renames leaves that previous version, which [`recover`] (called
    /// by every reader of a staged destination) puts back.
    ///
    /// [`recover`]: StagedDir::recover
    pub fn commit(mut self) -> Result<(), FsError> {
        sync_tree(&self.tmp)?;
        let previous = previous_of(&self.dst);
        // A previous version left by an earlier commit is either stale (the destination is
        // in place: removed) or the only copy (the destination is missing: put back first).
        Self::recover(&self.dst)?;
        let replaced = self.dst.exists();
        if replaced {
            rename(&self.dst, &previous)?;
        }
        rename(&self.tmp, &self.dst)?;
        self.committed = true;
        if replaced {
            remove_dir_all_durable(&previous)?;
        }
        Ok(())
    }

    /// Completes an interrupted [`commit`](StagedDir::commit) of `dst`: puts the previous
    /// version back when the kill came between the two renames, removes it when the new one
    /// is already in place. Returns whether anything was done.
    pub fn recover(dst: &Path) -> Result<bool, FsError> {
        let previous = previous_of(dst);
        if !previous.exists() {
            return Ok(false);
        }
        if dst.exists() {
            remove_dir_all_durable(&previous)?;
        } else {
            rename(&previous, dst)?;
        }
        Ok(true)
    }
}

impl Drop for StagedDir {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.tmp);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn write_replaces_whole_and_leaves_no_temporary() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("a.json");
        write(&p, b"one").unwrap();
        write(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        let names: Vec<_> = std::fs::read_dir(d.path()).unwrap().collect();
        assert_eq!(names.len(), 1, "only the target remains");
    }

    #[test]
    fn a_failing_fill_keeps_the_old_file() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("a.bin");
        write(&p, b"old").unwrap();
        let r: Result<(), FsError> = write_with(&p, |w| {
            w.write_all(b"half").map_err(io("write", &p))?;
            Err(FsError::Io {
                op: "encode",
                path: p.clone(),
                source: std::io::Error::other("bad value"),
            })
        });
        assert!(r.is_err());
        assert_eq!(std::fs::read(&p).unwrap(), b"old");
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 1);
    }

    #[test]
    fn temporary_names_are_unique() {
        let p = Path::new("/x/y.json");
        assert_ne!(unique_beside(p, "tmp"), unique_beside(p, "tmp"));
        assert!(unique_beside(p, "tmp")
            .to_string_lossy()
            .contains(&format!("-{}-", std::process::id())));
    }

    #[test]
    fn staged_dir_commits_whole_and_replaces() {
        let d = tempfile::tempdir().unwrap();
        let dst = d.path().join("ckpt");
        let s = StagedDir::new(&dst).unwrap();
        std::fs::write(s.path().join("a"), b"1").unwrap();
        assert!(!dst.exists(), "nothing visible before the commit");
        s.commit().unwrap();
        assert_eq!(std::fs::read(dst.join("a")).unwrap(), b"1");
        let s = StagedDir::new(&dst).unwrap();
        std::fs::write(s.path().join("b"), b"2").unwrap();
        s.commit().unwrap();
        assert!(!dst.join("a").exists());
        assert_eq!(std::fs::read(dst.join("b")).unwrap(), b"2");
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 1);
    }

    #[test]
    fn a_linked_copy_rewrites_without_touching_the_original_until_commit() {
        let d = tempfile::tempdir().unwrap();
        let dst = d.path().join("ds");
        std::fs::create_dir_all(dst.join("meta")).unwrap();
        std::fs::write(dst.join("meta/info.json"), b"old").unwrap();
        std::fs::write(dst.join("data.bin"), b"kept").unwrap();
        let s = StagedDir::linked_copy(&dst).unwrap();
        write(&s.path().join("meta/info.json"), b"new").unwrap();
        assert_eq!(std::fs::read(dst.join("meta/info.json")).unwrap(), b"old");
        s.commit().unwrap();
        assert_eq!(std::fs::read(dst.join("meta/info.json")).unwrap(), b"new");
        assert_eq!(std::fs::read(dst.join("data.bin")).unwrap(), b"kept");
    }

    #[test]
    fn leftovers_of_killed_writers_are_recognised_and_removed() {
        assert!(is_leftover(".a.json.tmp-12-0", None));
        assert!(is_leftover(".checkpoint.staged-3-7", Some("checkpoint")));
        assert!(!is_leftover(".other.staged-3-7", Some("checkpoint")));
        assert!(!is_leftover("a.json", None));
        assert!(!is_leftover(".lock", None));
        let d = tempfile::tempdir().unwrap();
        std::fs::create_dir(d.path().join(".ds.staged-1-0")).unwrap();
        std::fs::create_dir(d.path().join(".other.staged-1-0")).unwrap();
        std::fs::write(d.path().join(".ds.tmp-1-1"), b"x").unwrap();
        std::fs::write(d.path().join("keep"), b"x").unwrap();
        remove_leftovers_of(&d.path().join("ds")).unwrap();
        let mut left: Vec<String> = std::fs::read_dir(d.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        left.sort();
        assert_eq!(left, [".other.staged-1-0", "keep"]);
        remove_leftovers(d.path()).unwrap();
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 1);
    }

    #[test]
    fn a_commit_after_an_interrupted_one_keeps_the_only_copy() {
        let d = tempfile::tempdir().unwrap();
        let dst = d.path().join("ckpt");
        let s = StagedDir::new(&dst).unwrap();
        std::fs::write(s.path().join("a"), b"1").unwrap();
        s.commit().unwrap();
        // Interrupted between the renames of the next commit: only `.ckpt.previous` holds it.
        std::fs::rename(&dst, previous_of(&dst)).unwrap();
        let s = StagedDir::new(&dst).unwrap();
        std::fs::write(s.path().join("b"), b"2").unwrap();
        s.commit().unwrap();
        assert_eq!(std::fs::read(dst.join("b")).unwrap(), b"2");
        assert!(!previous_of(&dst).exists());
    }

    #[test]
    fn a_dropped_stage_leaves_nothing() {
        let d = tempfile::tempdir().unwrap();
        let dst = d.path().join("ckpt");
        {
            let s = StagedDir::new(&dst).unwrap();
            std::fs::write(s.path().join("a"), b"1").unwrap();
        }
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 0);
    }

    #[test]
    fn recover_puts_back_a_version_caught_between_the_renames() {
        let d = tempfile::tempdir().unwrap();
        let dst = d.path().join("data");
        std::fs::create_dir(&dst).unwrap();
        std::fs::write(dst.join("a"), b"1").unwrap();
        // A kill after `dst -> .data.previous` and before the staged rename.
        std::fs::rename(&dst, previous_of(&dst)).unwrap();
        assert!(StagedDir::recover(&dst).unwrap());
        assert_eq!(std::fs::read(dst.join("a")).unwrap(), b"1");
        // A kill after both renames, before the previous version was removed.
        std::fs::create_dir(previous_of(&dst)).unwrap();
        assert!(StagedDir::recover(&dst).unwrap());
        assert!(!previous_of(&dst).exists());
        assert!(!StagedDir::recover(&dst).unwrap());
    }
}
