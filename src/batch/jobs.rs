//! The items of a batch: read from a manifest (JSONL or CSV) or discovered in a folder, and the
//! deterministic shard partition.
//!
//! **JSONL** (`.jsonl`, `.ndjson`; one object a line, blank lines and `#` lines skipped):
//! `{"id": "chair", "kind": "zero123pp", "inputs": {"rgb": "chair.png", "normals": "chair_n.png"},
//! "overrides": {"normal_space": "world", "background": "grey", "mask": "alpha"}}`. `inputs` is
//! an object (`dir` for views, `normals` + optional `rgb` for zero123pp, `bundle` for kiss3d) or
//! a path: a folder (a views folder with cameras.json, or a folder holding `normals.png` +
//! `rgb.png`, or `bundle.png`) or a Kiss3DGen bundle file. `kind` may be left out when the
//! inputs say it. **CSV** (`.csv`): a header naming the columns `id`, `inputs` and optionally
//! `kind` and `overrides`; `inputs` is a path or `rgb=A;normals=B` / `bundle=A`, `overrides` is
//! `key=value;key=value`; fields are not quoted (no commas in paths). Relative paths are relative
//! to the manifest's folder. **A folder of items**: each sub-folder is an item named after it,
//! its kind found as for a folder path.
//!
//! Ids name output folders: 1 to 128 characters of `A-Z a-z 0-9 . _ -`, not starting with `.`,
//! unique in the batch.

use super::inputs::{InputKind, InputOptions, ItemSource};
use crate::{Error, Result};
use serde::Deserialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// One item of a batch.
#[derive(Clone, Debug, PartialEq)]
pub struct Item {
    pub id: String,
    pub source: ItemSource,
    pub options: InputOptions,
}

/// Reads a manifest file or discovers the items of a folder.
pub fn discover(path: &Path) -> Result<Vec<Item>> {
    let items = if path.is_dir() {
        discover_folder(path)?
    } else {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let base = path.parent().unwrap_or(Path::new("."));
        match path.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase()).as_deref() {
            Some("jsonl" | "ndjson") => parse_jsonl(&text, base, path)?,
            Some("csv") => parse_csv(&text, base, path)?,
            _ => {
                return Err(Error::format(path, "not a manifest: expected a .jsonl or .csv file, or a folder of items"))
            }
        }
    };
    let mut seen: HashMap<&str, usize> = HashMap::new();
    for (i, it) in items.iter().enumerate() {
        if let Some(j) = seen.insert(&it.id, i) {
            return Err(Error::format(path, format!("id `{}` is used by items {} and {}", it.id, j + 1, i + 1)));
        }
    }
    if items.is_empty() {
        return Err(Error::format(path, "no items"));
    }
    Ok(items)
}

/// Checks an id (module docs).
pub fn check_id(id: &str) -> std::result::Result<(), String> {
    let ok = !id.is_empty()
        && id.len() <= 128
        && !id.starts_with('.')
        && id.chars().all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'));
    if ok {
        Ok(())
    } else {
        Err(format!("id `{id}`: use 1 to 128 characters of A-Z a-z 0-9 . _ - , not starting with `.`"))
    }
}

fn discover_folder(dir: &Path) -> Result<Vec<Item>> {
    let mut subs = Vec::new();
    for e in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let p = e.map_err(|e| Error::io(dir, e))?.path();
        let hidden = p.file_name().and_then(|n| n.to_str()).is_none_or(|n| n.starts_with('.'));
        if p.is_dir() && !hidden {
            subs.push(p);
        }
    }
    subs.sort();
    subs.into_iter()
        .map(|p| {
            let id = p.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
            check_id(&id).map_err(|m| Error::format(&p, m))?;
            let source = source_from_path(&p, None).map_err(|m| Error::format(&p, m))?;
            Ok(Item { id, source, options: InputOptions::default() })
        })
        .collect()
}

/// The source a path names, for `kind` (or the kind the path shows).
fn source_from_path(p: &Path, kind: Option<InputKind>) -> std::result::Result<ItemSource, String> {
    if p.is_dir() {
        let has = |f: &str| p.join(f).is_file();
        let found = if has("cameras.json") {
            InputKind::Views
        } else if has("bundle.png") {
            InputKind::Kiss3d
        } else if has("normals.png") {
            InputKind::Zero123pp
        } else {
            match kind {
                Some(k) => k,
                None => return Err("no cameras.json, bundle.png or normals.png: cannot tell the input kind".into()),
            }
        };
        let k = kind.unwrap_or(found);
        return Ok(match k {
            InputKind::Views => ItemSource::Views { dir: p.to_path_buf() },
            InputKind::Kiss3d => ItemSource::Kiss3d { bundle: p.join("bundle.png") },
            InputKind::Zero123pp => {
                ItemSource::Zero123pp { normals: p.join("normals.png"), rgb: has("rgb.png").then(|| p.join("rgb.png")) }
            }
        });
    }
    match kind {
        Some(InputKind::Kiss3d) => Ok(ItemSource::Kiss3d { bundle: p.to_path_buf() }),
        // A missing folder is reported when the item is read, as the views reader does.
        Some(InputKind::Views) => Ok(ItemSource::Views { dir: p.to_path_buf() }),
        Some(InputKind::Zero123pp) => {
            Err("a zero123pp item is a folder (normals.png, rgb.png) or `normals` + `rgb` files".into())
        }
        None => Err(format!("{}: not a folder; give `kind` for a file", p.display())),
    }
}

fn source_from_files(
    files: &HashMap<String, PathBuf>,
    kind: Option<InputKind>,
) -> std::result::Result<ItemSource, String> {
    let get = |k: &str| files.get(k).cloned();
    let unknown: Vec<&String> =
        files.keys().filter(|k| !matches!(k.as_str(), "dir" | "rgb" | "normals" | "bundle")).collect();
    if !unknown.is_empty() {
        return Err(format!("unknown input key(s) {unknown:?}: use dir, rgb + normals, or bundle"));
    }
    let kind = kind
        .or_else(|| {
            if files.contains_key("dir") {
                Some(InputKind::Views)
            } else if files.contains_key("bundle") {
                Some(InputKind::Kiss3d)
            } else if files.contains_key("normals") {
                Some(InputKind::Zero123pp)
            } else {
                None
            }
        })
        .ok_or("inputs need `dir`, `normals` (+ `rgb`) or `bundle`")?;
    let need = |k: &str| get(k).ok_or_else(|| format!("a {} item needs `{k}` in its inputs", kind.name()));
    Ok(match kind {
        InputKind::Views => ItemSource::Views { dir: need("dir")? },
        InputKind::Kiss3d => ItemSource::Kiss3d { bundle: need("bundle")? },
        InputKind::Zero123pp => ItemSource::Zero123pp { normals: need("normals")?, rgb: get("rgb") },
    })
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct JsonItem {
    id: String,
    #[serde(default)]
    kind: Option<String>,
    inputs: JsonInputs,
    #[serde(default)]
    overrides: InputOptions,
}

#[derive(Deserialize)]
#[serde(untagged)]
enum JsonInputs {
    Path(String),
    Files(HashMap<String, String>),
}

fn parse_kind(s: Option<&str>) -> std::result::Result<Option<InputKind>, String> {
    match s {
        None | Some("") => Ok(None),
        Some(k) => {
            InputKind::parse(k).map(Some).ok_or_else(|| format!("kind `{k}`: expected views, zero123pp or kiss3d"))
        }
    }
}

fn parse_jsonl(text: &str, base: &Path, path: &Path) -> Result<Vec<Item>> {
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let at = |m: String| Error::format(path, format!("line {}: {m}", n + 1));
        let j: JsonItem = serde_json::from_str(line).map_err(|e| at(e.to_string()))?;
        check_id(&j.id).map_err(at)?;
        let kind = parse_kind(j.kind.as_deref()).map_err(at)?;
        let source = match j.inputs {
            JsonInputs::Path(p) => source_from_path(&base.join(p), kind),
            JsonInputs::Files(f) => source_from_files(&f.into_iter().map(|(k, v)| (k, base.join(v))).collect(), kind),
        }
        .map_err(at)?;
        out.push(Item { id: j.id, source, options: j.overrides });
    }
    Ok(out)
}

fn parse_csv(text: &str, base: &Path, path: &Path) -> Result<Vec<Item>> {
    let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty() && !l.starts_with('#'));
    let (_, header) = lines.next().ok_or_else(|| Error::format(path, "empty CSV"))?;
    let cols: Vec<String> = header.split(',').map(|c| c.trim().to_ascii_lowercase()).collect();
    let col = |name: &str| cols.iter().position(|c| c == name);
    let (Some(ci), Some(cin)) = (col("id"), col("inputs")) else {
        return Err(Error::format(path, format!("line 1: the header needs `id` and `inputs` columns, got {cols:?}")));
    };
    if let Some(c) = cols.iter().find(|c| !matches!(c.as_str(), "id" | "inputs" | "kind" | "overrides")) {
        return Err(Error::format(path, format!("line 1: unknown column `{c}` (id, inputs, kind, overrides)")));
    }
    let (ck, co) = (col("kind"), col("overrides"));
    let mut out = Vec::new();
    for (n, line) in lines {
        let at = |m: String| Error::format(path, format!("line {}: {m}", n + 1));
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        if f.len() != cols.len() {
            return Err(at(format!("{} fields, the header has {}", f.len(), cols.len())));
        }
        let id = f[ci].to_string();
        check_id(&id).map_err(at)?;
        let kind = parse_kind(ck.map(|c| f[c])).map_err(at)?;
        let pairs = |s: &str| -> std::result::Result<Vec<(String, String)>, String> {
            s.split(';')
                .filter(|p| !p.trim().is_empty())
                .map(|p| {
                    p.split_once('=')
                        .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
                        .ok_or_else(|| format!("`{p}`: expected key=value"))
                })
                .collect()
        };
        let inputs = f[cin];
        let source = if inputs.contains('=') {
            let files = pairs(inputs).map_err(at)?.into_iter().map(|(k, v)| (k, base.join(v))).collect();
            source_from_files(&files, kind)
        } else {
            source_from_path(&base.join(inputs), kind)
        }
        .map_err(at)?;
        let options = match co.map(|c| f[c]).filter(|s| !s.is_empty()) {
            None => InputOptions::default(),
            Some(s) => {
                let obj: serde_json::Map<String, serde_json::Value> =
                    pairs(s).map_err(at)?.into_iter().map(|(k, v)| (k, serde_json::Value::String(v))).collect();
                serde_json::from_value(serde_json::Value::Object(obj)).map_err(|e| at(format!("overrides: {e}")))?
            }
        };
        out.push(Item { id, source, options });
    }
    Ok(out)
}

/// Shard `index` of `count` (0-based).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    pub index: u32,
    pub count: u32,
}

impl Default for Shard {
    fn default() -> Self {
        Shard { index: 0, count: 1 }
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl Shard {
    /// Parses `I/N` with 0 ≤ I < N.
    pub fn parse(s: &str) -> std::result::Result<Shard, String> {
        let bad = || format!("shard `{s}`: expected I/N with 0 <= I < N (0-based)");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) = (i.trim().parse::<u32>().map_err(|_| bad())?, n.trim().parse::<u32>().map_err(|_| bad())?);
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }

    /// The shard the scheduler's environment names, read through `var`: Slurm job arrays
    /// (`SLURM_ARRAY_TASK_ID` − `SLURM_ARRAY_TASK_MIN` (0 when unset) of
    /// `SLURM_ARRAY_TASK_COUNT`), else Kubernetes Indexed Jobs (`JOB_COMPLETION_INDEX` of
    /// `DIMER_SHARD_COUNT`, which the Job sets to its `completions`). `None` when neither is set.
    pub fn from_env(var: impl Fn(&str) -> Option<String>) -> std::result::Result<Option<Shard>, String> {
        let num = |k: &str| -> std::result::Result<Option<u32>, String> {
            match var(k) {
                None => Ok(None),
                Some(v) => v.trim().parse().map(Some).map_err(|_| format!("{k}=`{v}` is not a non-negative integer")),
            }
        };
        if let Some(id) = num("SLURM_ARRAY_TASK_ID")? {
            let count =
                num("SLURM_ARRAY_TASK_COUNT")?.ok_or("SLURM_ARRAY_TASK_ID is set but SLURM_ARRAY_TASK_COUNT is not")?;
            let min = num("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
            let index = id.checked_sub(min).ok_or("SLURM_ARRAY_TASK_ID is below SLURM_ARRAY_TASK_MIN")?;
            return Shard::parse(&format!("{index}/{count}"))
                .map(Some)
                .map_err(|e| format!("{e} (from SLURM_ARRAY_TASK_*: use a contiguous --array, step 1)"));
        }
        if let Some(index) = num("JOB_COMPLETION_INDEX")? {
            let count = num("DIMER_SHARD_COUNT")?
                .ok_or("JOB_COMPLETION_INDEX is set but DIMER_SHARD_COUNT is not: set it to the Job's completions")?;
            return Shard::parse(&format!("{index}/{count}"))
                .map(Some)
                .map_err(|e| format!("{e} (from JOB_COMPLETION_INDEX)"));
        }
        Ok(None)
    }

    /// Whether item `id` belongs to this shard: FNV-1a of the id, modulo the count (independent
    /// of the manifest's order, so adding items moves no existing item to another shard).
    pub fn contains(&self, id: &str) -> bool {
        self.count <= 1
            || super::resume::fnv1a(id.as_bytes(), super::resume::FNV_OFFSET) % self.count as u64 == self.index as u64
    }

    /// A file-name tag: empty for one shard, `.shard-I-of-N` otherwise.
    pub fn tag(&self) -> String {
        if self.count <= 1 {
            String::new()
        } else {
            format!(".shard-{}-of-{}", self.index, self.count)
        }
    }
}
