//! Atomic file writes: write a temporary file beside the target, then rename it over the target; and whole output
//! folders written under a staging name and renamed into place.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use matfusion_core::{Error, Result};

/// Writes `path` through `write`, atomically: readers see the old file or the complete new one, never a part.
/// On any error the temporary file is removed and the target is left as it was.
pub fn write_atomic<F>(path: &Path, write: F) -> Result<()>
where
    F: FnOnce(&mut BufWriter<File>) -> std::io::Result<()>,
{
    let tmp = temp_path(path);
    let result = (|| {
        let file = File::create(&tmp)?;
        let mut writer = BufWriter::new(file);
        write(&mut writer)?;
        writer.flush()?;
        writer.get_ref().sync_all()?;
        drop(writer);
        std::fs::rename(&tmp, path)
    })();
    result.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })
}

/// A file written in several steps that appears at its target path only when [`PendingFile::commit`] succeeds;
/// dropped uncommitted (an error, a panic elsewhere), it removes its temporary file.
pub struct PendingFile {
    target: PathBuf,
    tmp: PathBuf,
    file: BufWriter<File>,
    committed: bool,
}

impl PendingFile {
    /// Creates the temporary file beside `target`.
    pub fn create(target: &Path) -> Result<Self> {
        let tmp = temp_path(target);
        let file = File::create(&tmp).map_err(|e| Error::io(target, e))?;
        Ok(PendingFile { target: target.to_path_buf(), tmp, file: BufWriter::new(file), committed: false })
    }

    /// The target path (for error messages).
    pub fn target(&self) -> &Path {
        &self.target
    }

    /// Flushes, syncs and renames the file into place (renaming an open file is atomic on the systems we run on;
    /// the handle closes when `self` drops).
    pub fn commit(mut self) -> Result<()> {
        let result = (|| {
            self.file.flush()?;
            self.file.get_ref().sync_all()?;
            std::fs::rename(&self.tmp, &self.target)
        })();
        // Committed or failed, the temporary file is dealt with here, not again by Drop.
        self.committed = true;
        result.map_err(|e| {
            let _ = std::fs::remove_file(&self.tmp);
            Error::io(&self.target, e)
        })
    }
}

impl Write for PendingFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.file.write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

impl std::io::Seek for PendingFile {
    fn seek(&mut self, pos: std::io::SeekFrom) -> std::io::Result<u64> {
        self.file.seek(pos)
    }
}

impl Drop for PendingFile {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

fn temp_path(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp{}", std::process::id()))
}

/// Marks a `<out>.partial` staging folder as made by [`write_folder_atomically`]: a leftover of an interrupted run
/// is removed, anything else of that name is left alone (it may be the user's).
const STAGING_MARKER: &str = ".matfusion-partial";

fn staging_path(out: &Path) -> PathBuf {
    PathBuf::from(format!("{}.partial", out.display()))
}

/// Whether `path` can take a file from [`write_atomic`]: not a folder, in a folder that exists. Commands that write one
/// file at the end of a long run check this before the run, so that a mistyped path does not cost the run.
pub fn check_output_file(path: &Path) -> Result<()> {
    // `Path` drops a trailing slash: `new/` would pass as the file `new` in the current folder.
    if path.is_dir() || path.as_os_str().to_string_lossy().ends_with('/') {
        return Err(Error::format(path, "names a folder; the output is a file"));
    }
    let parent = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    if parent.exists() && !parent.is_dir() {
        return Err(Error::format(path, format!("{} is not a folder", parent.display())));
    }
    if !parent.is_dir() {
        return Err(Error::format(path, format!("the folder {} does not exist", parent.display())));
    }
    Ok(())
}

/// Whether `out` can take a folder from [`write_folder_atomically`]: absent or an empty folder, with no
/// `<out>.partial` of someone else's beside it. Commands check this before their work, not only when they write.
pub fn check_output_folder(out: &Path) -> Result<()> {
    if out.exists() {
        if !out.is_dir() {
            return Err(Error::format(out, "the output exists and is not a folder"));
        }
        if std::fs::read_dir(out).map_err(|e| Error::io(out, e))?.next().is_some() {
            return Err(Error::format(out, "output folder exists and is not empty"));
        }
    }
    let staging = staging_path(out);
    if staging.exists() && !staging.join(STAGING_MARKER).is_file() {
        return Err(Error::format(
            &staging,
            "exists and was not made by matfusion; the output is staged under this name: move it away",
        ));
    }
    Ok(())
}

/// Runs `write` on the staging folder `<out>.partial` and renames it to `out` when it succeeds (removing it when it
/// fails), so that `out` is either complete or absent. `out` must pass [`check_output_folder`].
pub fn write_folder_atomically<R>(out: &Path, write: impl FnOnce(&Path) -> Result<R>) -> Result<R> {
    check_output_folder(out)?;
    let staging = staging_path(out);
    if staging.exists() {
        std::fs::remove_dir_all(&staging).map_err(|e| Error::io(&staging, e))?;
    }
    let marker = staging.join(STAGING_MARKER);
    std::fs::create_dir_all(&staging)
        .and_then(|()| File::create(&marker).map(drop))
        .map_err(|e| Error::format(out, format!("cannot create the output folder ({}): {e}", staging.display())))?;
    let finish = |result: R| -> Result<R> {
        std::fs::remove_file(&marker).map_err(|e| Error::io(&marker, e))?;
        if out.exists() {
            std::fs::remove_dir(out).map_err(|e| Error::io(out, e))?;
        }
        std::fs::rename(&staging, out).map_err(|e| Error::io(out, e))?;
        Ok(result)
    };
    match write(&staging).and_then(finish) {
        Ok(result) => Ok(result),
        Err(e) => {
            let _ = std::fs::remove_dir_all(&staging);
            Err(e)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failed_write_leaves_old_content_and_no_temp_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.txt");
        std::fs::write(&path, "old").unwrap();
        let err = write_atomic(&path, |w| {
            w.write_all(b"half")?;
            Err(std::io::Error::other("disk full"))
        })
        .unwrap_err();
        assert!(err.to_string().contains("out.txt"), "{err}");
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "old");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
        write_atomic(&path, |w| w.write_all(b"new")).unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "new");
    }

    #[test]
    fn a_folder_appears_complete_or_not_at_all_and_foreign_staging_folders_are_kept() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        let written = write_folder_atomically(&out, |d| {
            std::fs::write(d.join("a.txt"), "a").map_err(|e| Error::io(d, e))?;
            Ok(7)
        });
        assert_eq!(written.unwrap(), 7);
        assert_eq!(std::fs::read_dir(&out).unwrap().count(), 1, "only the written file, not the marker");
        assert!(!staging_path(&out).exists());
        // A failing write leaves nothing.
        let failed = dir.path().join("failed");
        let err = write_folder_atomically(&failed, |_| -> Result<()> { Err(Error::format("x", "broken")) });
        assert!(err.is_err() && !failed.exists() && !staging_path(&failed).exists());
        // A leftover staging folder of ours is replaced; someone else's is refused and left as it was.
        let again = dir.path().join("again");
        std::fs::create_dir_all(staging_path(&again)).unwrap();
        std::fs::write(staging_path(&again).join(STAGING_MARKER), "").unwrap();
        assert!(write_folder_atomically(&again, |_| Ok(())).is_ok() && again.is_dir());
        let theirs = dir.path().join("theirs");
        std::fs::create_dir_all(staging_path(&theirs)).unwrap();
        std::fs::write(staging_path(&theirs).join("important.txt"), "x").unwrap();
        let err = write_folder_atomically(&theirs, |_| Ok(())).unwrap_err().to_string();
        assert!(err.contains("not made by matfusion"), "{err}");
        assert!(staging_path(&theirs).join("important.txt").is_file() && !theirs.exists());
        // An output that is a file, or a non-empty folder, is refused before any work.
        let file = dir.path().join("file.txt");
        std::fs::write(&file, "x").unwrap();
        assert!(check_output_folder(&file).unwrap_err().to_string().contains("not a folder"));
        assert!(check_output_folder(&out).unwrap_err().to_string().contains("not empty"));
    }

    #[test]
    fn an_output_file_needs_an_existing_folder_and_must_not_be_one() {
        let dir = tempfile::tempdir().unwrap();
        assert!(check_output_file(&dir.path().join("traj.txt")).is_ok());
        assert!(check_output_file(Path::new("relative.txt")).is_ok());
        let err = check_output_file(&dir.path().join("missing/traj.txt")).unwrap_err().to_string();
        assert!(err.contains("missing") && err.contains("does not exist"), "{err}");
        assert!(check_output_file(dir.path()).unwrap_err().to_string().contains("names a folder"));
        let new_folder = format!("{}/new/", dir.path().display());
        assert!(check_output_file(Path::new(&new_folder)).unwrap_err().to_string().contains("names a folder"));
        let file = dir.path().join("file.txt");
        std::fs::write(&file, "x").unwrap();
        let err = check_output_file(&file.join("traj.txt")).unwrap_err().to_string();
        assert!(err.contains("file.txt is not a folder"), "{err}");
    }
}
