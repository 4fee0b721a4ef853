//! Atomic file writes and the user cache folder.
//!
//! `write_atomic` is the one way dimer writes a file: the content is streamed into a temporary
//! sibling (`.NAME.PID-N.tmp`, same folder so the rename stays on one file system), flushed and
//! fsynced, renamed over the target, and the folder is fsynced where the platform allows it. A
//! reader therefore sees the old file or the complete new one, also after a crash or `kill -9`
//! (what resuming a batch or a training run relies on). On any error the temporary file is
//! removed and the target is left as it was.

use crate::{Error, Result};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// Writes `path` atomically from `fill`, which streams the content into the writer it is given
/// (buffered; map its I/O errors with `Error::io(path, e)`). Errors name `path`.
pub fn write_atomic(path: impl AsRef<Path>, fill: impl FnOnce(&mut dyn Write) -> Result<()>) -> Result<()> {
    let path = path.as_ref();
    let tmp = temp_sibling(path)?;
    let result = (|| -> Result<()> {
        let file = std::fs::File::create(&tmp).map_err(|e| Error::io(path, e))?;
        let mut w = BufWriter::with_capacity(1 << 20, file);
        fill(&mut w)?;
        let file = w.into_inner().map_err(|e| Error::io(path, e.into_error()))?;
        file.sync_all().map_err(|e| Error::io(path, e))?;
        drop(file);
        std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
        return result;
    }
    sync_parent(path);
    Ok(())
}

/// `write_atomic` of a byte slice.
pub fn write_file(path: impl AsRef<Path>, bytes: &[u8]) -> Result<()> {
    let path = path.as_ref();
    write_atomic(path, |w| w.write_all(bytes).map_err(|e| Error::io(path, e)))
}

/// `.NAME.PID-N.tmp` beside `path`; N counts within the process so that two threads writing the
/// same target never share a temporary file.
fn temp_sibling(path: &Path) -> Result<PathBuf> {
    static SEQ: AtomicU64 = AtomicU64::new(0);
    let name = path.file_name().ok_or_else(|| Error::format(path, "not a file path"))?;
    let mut tmp = std::ffi::OsString::from(".");
    tmp.push(name);
    tmp.push(format!(".{}-{}.tmp", std::process::id(), SEQ.fetch_add(1, Ordering::Relaxed)));
    Ok(path.with_file_name(tmp))
}

/// Makes the rename durable: fsync of the containing folder (Unix; elsewhere a no-op). Failure is
/// not an error: the file itself is complete either way.
fn sync_parent(path: &Path) {
    #[cfg(unix)]
    {
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
    }
    #[cfg(not(unix))]
    let _ = path;
}

/// The user cache folder: `DIMER_CACHE_DIR`, else `$XDG_CACHE_HOME/dimer`, else
/// `~/.cache/dimer`; `None` when none of these variables is set. Not created here.
pub fn cache_dir() -> Option<PathBuf> {
    std::env::var_os("DIMER_CACHE_DIR")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("XDG_CACHE_HOME").map(|d| PathBuf::from(d).join("dimer")))
        .or_else(|| std::env::var_os("HOME").map(|d| PathBuf::from(d).join(".cache/dimer")))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("dimer-io-fs-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn entries(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> =
            std::fs::read_dir(dir).unwrap().flatten().map(|e| e.file_name().to_string_lossy().into_owned()).collect();
        v.sort();
        v
    }

    #[test]
    fn a_successful_write_replaces_the_file() {
        let d = scratch("ok");
        let p = d.join("out.bin");
        std::fs::write(&p, b"old content").unwrap();
        write_atomic(&p, |w| {
            w.write_all(b"new ").map_err(|e| Error::io(&p, e))?;
            w.write_all(b"content").map_err(|e| Error::io(&p, e))
        })
        .unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"new content");
        write_file(&p, b"third").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"third");
        assert_eq!(entries(&d), ["out.bin"], "no temporary file left");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_failing_writer_leaves_the_target_and_no_temporary_file() {
        let d = scratch("fail");
        let p = d.join("out.bin");
        std::fs::write(&p, b"old content").unwrap();
        let e = write_atomic(&p, |w| {
            w.write_all(b"partial").map_err(|e| Error::io(&p, e))?;
            Err(Error::format(&p, "the producer failed"))
        })
        .unwrap_err();
        assert!(e.to_string().contains("the producer failed"), "{e}");
        assert_eq!(std::fs::read(&p).unwrap(), b"old content");
        assert_eq!(entries(&d), ["out.bin"]);
        // A target that did not exist stays absent.
        let q = d.join("new.bin");
        assert!(write_atomic(&q, |_| Err(Error::format(&q, "no"))).is_err());
        assert_eq!(entries(&d), ["out.bin"]);
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_missing_folder_is_an_error_naming_the_target() {
        let d = scratch("nodir");
        let p = d.join("no/such/folder/out.bin");
        let e = write_file(&p, b"x").unwrap_err();
        assert!(e.to_string().contains("out.bin"), "{e}");
        let _ = std::fs::remove_dir_all(&d);
    }
}
