//! Idempotent item outputs: each item's files are written into a staging folder
//! (`OUT/.staging/SHARD/ID`, every file fsynced by `io::write_file`) and the finished folder is
//! renamed to `OUT/items/ID` in one step, so `OUT/items/` only ever holds complete items, also
//! after `kill -9`. An item is finished when `OUT/items/ID/report.json` says `"status": "ok"`
//! with the hash of the item's current inputs and options and every output it lists exists;
//! a rerun skips it. Failed items (a report with `"status": "failed"`) are retried. A run
//! first removes its own shard's staging folder (what a killed run left).
//!
//! The hash is 64-bit FNV-1a over the input files (relative name, length, bytes) and the
//! canonical JSON of the options: a change detector, not a cryptographic digest.

use crate::{Error, Result};
use std::path::{Path, PathBuf};

pub const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

/// 64-bit FNV-1a of `bytes`, continuing from `h` (`FNV_OFFSET` to start).
pub fn fnv1a(bytes: &[u8], mut h: u64) -> u64 {
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// The hash of an item: its files (in the given order) and `options` (canonical JSON text).
pub fn item_hash(files: &[PathBuf], options: &str) -> Result<String> {
    let mut h = fnv1a(options.as_bytes(), FNV_OFFSET);
    for f in files {
        let bytes = std::fs::read(f).map_err(|e| Error::io(f, e))?;
        let name = f.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        h = fnv1a(name.as_bytes(), h);
        h = fnv1a(&(bytes.len() as u64).to_le_bytes(), h);
        h = fnv1a(&bytes, h);
    }
    Ok(format!("{h:016x}"))
}

/// The folders of a batch's output.
#[derive(Clone, Debug)]
pub struct Layout {
    pub out: PathBuf,
    /// This shard's staging folder.
    pub staging: PathBuf,
}

impl Layout {
    /// Creates `OUT/items` and an empty staging folder for `shard_tag`.
    pub fn prepare(out: &Path, shard_tag: &str) -> Result<Layout> {
        let items = out.join("items");
        std::fs::create_dir_all(&items).map_err(|e| Error::io(&items, e))?;
        let staging = out.join(".staging").join(format!("run{shard_tag}"));
        if staging.exists() {
            std::fs::remove_dir_all(&staging).map_err(|e| Error::io(&staging, e))?;
        }
        std::fs::create_dir_all(&staging).map_err(|e| Error::io(&staging, e))?;
        Ok(Layout { out: out.to_path_buf(), staging })
    }

    pub fn item_dir(&self, id: &str) -> PathBuf {
        self.out.join("items").join(id)
    }

    /// A fresh staging folder for `id`.
    pub fn stage(&self, id: &str) -> Result<PathBuf> {
        let d = self.staging.join(id);
        if d.exists() {
            std::fs::remove_dir_all(&d).map_err(|e| Error::io(&d, e))?;
        }
        std::fs::create_dir_all(&d).map_err(|e| Error::io(&d, e))?;
        Ok(d)
    }

    /// The fit work folder of an item (checkpoints survive a kill; removed once it is done).
    pub fn work_dir(&self, id: &str, hash: &str) -> PathBuf {
        self.out.join(".work").join(format!("{id}.{hash}"))
    }

    /// Moves the staged folder of `id` to `OUT/items/ID`, replacing an older one: the old folder
    /// is first moved aside into staging, so a crash in between leaves no item (it is redone)
    /// rather than a mixed one.
    pub fn commit(&self, id: &str) -> Result<PathBuf> {
        let staged = self.staging.join(id);
        let dst = self.item_dir(id);
        if dst.exists() {
            let old = self.staging.join(format!("{id}.old"));
            if old.exists() {
                std::fs::remove_dir_all(&old).map_err(|e| Error::io(&old, e))?;
            }
            std::fs::rename(&dst, &old).map_err(|e| Error::io(&dst, e))?;
            std::fs::rename(&staged, &dst).map_err(|e| Error::io(&dst, e))?;
            std::fs::remove_dir_all(&old).map_err(|e| Error::io(&old, e))?;
        } else {
            std::fs::rename(&staged, &dst).map_err(|e| Error::io(&dst, e))?;
        }
        if let Ok(d) = std::fs::File::open(self.out.join("items")) {
            let _ = d.sync_all();
        }
        Ok(dst)
    }
}

/// The report of a finished item, when `OUT/items/ID` holds one that is `ok`, matches `hash`
/// and has all its outputs; `None` otherwise (absent, failed, stale or damaged: redo it).
pub fn finished(layout: &Layout, id: &str, hash: &str) -> Option<serde_json::Value> {
    let dir = layout.item_dir(id);
    let text = std::fs::read_to_string(dir.join("report.json")).ok()?;
    let r: serde_json::Value = serde_json::from_str(&text).ok()?;
    if r["status"] != "ok" || r["hash"] != hash {
        return None;
    }
    let outputs = r["outputs"].as_array()?;
    outputs.iter().all(|o| o.as_str().is_some_and(|f| dir.join(f).is_file())).then_some(r)
}
