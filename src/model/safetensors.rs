//! Weights in safetensors (docs/architecture.md §7).
//!
//! * The model config travels as JSON in the metadata key `dimer_config`. The official
//!   checkpoint (converted by `tools/convert_checkpoint.py`, or any file without that key) needs
//!   the config named explicitly (`--config official`).
//! * Tensors may be stored as F32, F16 or BF16. Names may carry the official `lrm_generator.`
//!   prefix (stripped); other non-model tensors (e.g. `lpips.*`) are ignored with a note.
//! * `check_header` validates every name, shape and dtype from the header alone, without reading
//!   tensor data; `load` then streams the data tensor by tensor to the device (one host copy of
//!   one tensor at a time), rejecting NaN/Inf, and `Weights::new` checks the set again.
//! * `save` / `write_tensors` write atomically (`io::write_atomic`).

use super::{expected_keys, Config, Weights};
use crate::gpu::Context;
use crate::tensor::{DType, Tensor};
use crate::{Error, Result};
use ::safetensors::tensor::{Dtype as StDtype, Metadata};
use half::{bf16, f16};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

/// Metadata key holding the model config as JSON.
pub const CONFIG_KEY: &str = "dimer_config";
/// Key prefix of the official checkpoint's model tensors.
pub const OFFICIAL_PREFIX: &str = "lrm_generator.";
/// Top-level modules of the model tree; other names in an unprefixed file are not model tensors.
const MODEL_ROOTS: [&str; 3] = ["encoder.", "transformer.", "synthesizer."];
/// Largest header we accept (the safetensors crate's limit).
const MAX_HEADER: u64 = 100_000_000;

/// Storage dtype of a tensor in a file.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FileDtype {
    F32,
    F16,
    BF16,
}

impl FileDtype {
    pub fn size(self) -> usize {
        match self {
            FileDtype::F32 => 4,
            FileDtype::F16 | FileDtype::BF16 => 2,
        }
    }
    fn name(self) -> &'static str {
        match self {
            FileDtype::F32 => "F32",
            FileDtype::F16 => "F16",
            FileDtype::BF16 => "BF16",
        }
    }
}

/// Device dtype of the loaded tensors.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum LoadDtype {
    /// F32 stays F32, F16 stays F16, BF16 becomes F32 (exact).
    #[default]
    Keep,
    F32,
    F16,
    /// The f16 fast path's mix ([`Weights::with_f16_projections`](super::Weights::with_f16_projections)):
    /// 2-D projection matrices outside the heads as F16, everything else F32, decoded tensor by
    /// tensor, so an official-size model never holds an f32 copy of its projections.
    F16Projections,
}

/// Whether the f16 fast path stores tensor `name` of `shape` as f16: the 2-D projection
/// matrices the transformer GEMMs read, not the triplane MLP heads (`synthesizer.`).
pub fn is_f16_projection(name: &str, shape: &[usize]) -> bool {
    shape.len() == 2 && !name.starts_with("synthesizer.")
}

#[derive(Clone, Debug, Default)]
pub struct LoadOptions {
    pub dtype: LoadDtype,
    /// Required when the file has no `dimer_config`; must agree with it when it has one.
    pub config: Option<Config>,
}

/// Storage dtype when saving.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum SaveDtype {
    /// Each tensor as it is on the device (F32 or F16).
    #[default]
    Keep,
    F32,
    F16,
}

/// One model tensor as the header describes it.
#[derive(Clone, Debug)]
pub struct Entry {
    /// Official model name (prefix stripped).
    pub name: String,
    /// Name in the file.
    pub file_name: String,
    pub dtype: FileDtype,
    pub shape: Vec<usize>,
    /// Byte range in the file (absolute).
    pub start: u64,
    pub end: u64,
}

/// A checked safetensors header.
#[derive(Clone, Debug)]
pub struct Header {
    pub path: PathBuf,
    pub config: Config,
    /// Whether the config came from the file's `dimer_config`.
    pub config_from_file: bool,
    /// Model tensors in file order.
    pub entries: Vec<Entry>,
    /// Names in the file that are not model tensors (ignored).
    pub ignored: Vec<String>,
}

/// Reads and checks a safetensors header against the model's key list, without reading any
/// tensor data: the file's size against the header, the config (`dimer_config` or `config`),
/// and every name, shape and dtype. All problems are listed in one error naming the file.
pub fn check_header(path: impl AsRef<Path>, config: Option<&Config>) -> Result<Header> {
    let path = path.as_ref();
    let mut f = File::open(path).map_err(|e| Error::io(path, e))?;
    let file_len = f.metadata().map_err(|e| Error::io(path, e))?.len();
    if file_len < 8 {
        return Err(Error::format(
            path,
            format!("truncated or not a safetensors file: {file_len} bytes, no header length"),
        ));
    }
    let mut nbuf = [0u8; 8];
    f.read_exact(&mut nbuf).map_err(|e| Error::io(path, e))?;
    let n = u64::from_le_bytes(nbuf);
    if n > MAX_HEADER || 8 + n > file_len {
        return Err(Error::format(
            path,
            format!("truncated or not a safetensors file: header length {n} but the file has {file_len} bytes"),
        ));
    }
    let mut hbuf = vec![0u8; n as usize];
    f.read_exact(&mut hbuf).map_err(|e| Error::io(path, e))?;
    let text = std::str::from_utf8(&hbuf)
        .map_err(|e| Error::format(path, format!("corrupt safetensors header (not UTF-8: {e})")))?;
    let meta: Metadata =
        serde_json::from_str(text).map_err(|e| Error::format(path, format!("corrupt safetensors header: {e}")))?;
    let data_start = 8 + n;
    let data_len = meta.data_len() as u64;
    if file_len < data_start + data_len {
        return Err(Error::format(
            path,
            format!(
                "truncated: the header describes {data_len} bytes of tensor data, the file holds {}",
                file_len - data_start
            ),
        ));
    }
    if file_len > data_start + data_len {
        return Err(Error::format(
            path,
            format!("corrupt: {} bytes after the last tensor the header describes", file_len - data_start - data_len),
        ));
    }

    // The config: from the file, from the caller, or both (then they must agree).
    let file_config = match meta.metadata().as_ref().and_then(|m| m.get(CONFIG_KEY)) {
        Some(json) => Some(
            serde_json::from_str::<Config>(json)
                .map_err(|e| Error::format(path, format!("bad `{CONFIG_KEY}` metadata: {e}")))?,
        ),
        None => None,
    };
    let (config, config_from_file) = match (file_config, config) {
        (Some(fc), Some(c)) if fc != *c => {
            return Err(Error::format(
                path,
                format!("the file's `{CONFIG_KEY}` is the `{}` config, which differs from the requested `{}` config", fc.name, c.name),
            ))
        }
        (Some(fc), _) => (fc, true),
        (None, Some(c)) => (c.clone(), false),
        (None, None) => {
            return Err(Error::format(
                path,
                format!(
                    "no `{CONFIG_KEY}` metadata (the official checkpoint carries none): name the config explicitly, e.g. --config official"
                ),
            ))
        }
    };

    // Names: strip the official prefix when the file uses it; everything else outside the
    // model tree is ignored.
    let names = meta.offset_keys();
    let prefixed = names.iter().any(|n| n.starts_with(OFFICIAL_PREFIX));
    let mut problems = Vec::new();
    let mut entries: Vec<Entry> = Vec::new();
    let mut ignored = Vec::new();
    let mut seen: HashMap<String, String> = HashMap::new();
    let mut present: Vec<(String, Vec<usize>)> = Vec::new(); // every model tensor, any dtype
    for file_name in names {
        let model_name = if prefixed {
            file_name.strip_prefix(OFFICIAL_PREFIX).map(str::to_string)
        } else if MODEL_ROOTS.iter().any(|r| file_name.starts_with(r)) {
            Some(file_name.clone())
        } else {
            None
        };
        let Some(name) = model_name else {
            ignored.push(file_name);
            continue;
        };
        if let Some(other) = seen.insert(name.clone(), file_name.clone()) {
            problems.push(format!("`{name}` appears twice (`{other}` and `{file_name}`)"));
            continue;
        }
        let Some(info) = meta.info(&file_name) else { continue };
        present.push((name.clone(), info.shape.clone()));
        let dtype = match info.dtype {
            StDtype::F32 => FileDtype::F32,
            StDtype::F16 => FileDtype::F16,
            StDtype::BF16 => FileDtype::BF16,
            other => {
                problems.push(format!("`{name}` has dtype {other:?}; DiMeR weights must be F32, F16 or BF16"));
                continue;
            }
        };
        entries.push(Entry {
            name,
            file_name,
            dtype,
            shape: info.shape.clone(),
            start: data_start + info.data_offsets.0 as u64,
            end: data_start + info.data_offsets.1 as u64,
        });
    }
    problems.extend(key_problems(&config, present.iter().map(|(n, s)| (n.as_str(), s.as_slice()))));
    if !problems.is_empty() {
        return Err(Error::format(
            path,
            format!(
                "weights do not match the `{}` config ({} problems):\n  {}",
                config.name,
                problems.len(),
                problems.join("\n  ")
            ),
        ));
    }
    Ok(Header { path: path.to_path_buf(), config, config_from_file, entries, ignored })
}

/// Missing, wrong-shape and unexpected names against `expected_keys(config)`, in the wording of
/// `Weights::new`.
fn key_problems<'a>(config: &Config, present: impl Iterator<Item = (&'a str, &'a [usize])>) -> Vec<String> {
    let present: BTreeMap<&str, &[usize]> = present.collect();
    let expected = expected_keys(config);
    let mut problems = Vec::new();
    for (name, shape) in &expected {
        match present.get(name.as_str()) {
            None => problems.push(format!("missing `{name}` {shape:?}")),
            Some(s) if *s != &shape[..] => problems.push(format!("`{name}` has shape {s:?}, expected {shape:?}")),
            Some(_) => {}
        }
    }
    let known: HashSet<&str> = expected.iter().map(|(n, _)| n.as_str()).collect();
    for name in present.keys() {
        if !known.contains(name) {
            problems.push(format!("unexpected `{name}`"));
        }
    }
    problems
}

/// Decoded values of one tensor.
enum Values {
    F32(Vec<f32>),
    F16(Vec<f16>),
}

fn decode(bytes: &[u8], dtype: FileDtype, target: LoadDtype) -> Values {
    let halves = || bytes.chunks_exact(2).map(|b| u16::from_le_bytes([b[0], b[1]]));
    match (dtype, target) {
        (FileDtype::F32, LoadDtype::F16) => Values::F16(
            bytes.chunks_exact(4).map(|b| f16::from_f32(f32::from_le_bytes([b[0], b[1], b[2], b[3]]))).collect(),
        ),
        (FileDtype::F32, _) => {
            Values::F32(bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
        }
        (FileDtype::F16, LoadDtype::F32) => Values::F32(halves().map(|h| f16::from_bits(h).to_f32()).collect()),
        (FileDtype::F16, _) => Values::F16(halves().map(f16::from_bits).collect()),
        (FileDtype::BF16, LoadDtype::F16) => {
            Values::F16(halves().map(|h| f16::from_f32(bf16::from_bits(h).to_f32())).collect())
        }
        (FileDtype::BF16, _) => Values::F32(halves().map(|h| bf16::from_bits(h).to_f32()).collect()),
    }
}

/// "`name`: 2 NaN, 1 Inf (first at flat index 7)" when the tensor holds non-finite values.
fn non_finite(name: &str, vals: impl Iterator<Item = f32>, what: &str) -> Option<String> {
    let (mut nan, mut inf, mut first) = (0usize, 0usize, None);
    for (i, v) in vals.enumerate() {
        if !v.is_finite() {
            if v.is_nan() {
                nan += 1
            } else {
                inf += 1
            }
            first.get_or_insert(i);
        }
    }
    first.map(|i| format!("`{name}`: {nan} NaN, {inf} Inf{what} (first at flat index {i})"))
}

/// Loads a weight file onto the device: header check (names, shapes, dtypes, config), then the
/// tensors one by one (each is read, converted, checked for NaN/Inf and uploaded before the next
/// is read), then `Weights::new`.
pub fn load(ctx: &Context, path: impl AsRef<Path>, opts: &LoadOptions) -> Result<Weights> {
    let path = path.as_ref();
    let header = check_header(path, opts.config.as_ref())?;
    if !header.ignored.is_empty() {
        let shown: Vec<&str> = header.ignored.iter().take(5).map(|s| s.as_str()).collect();
        eprintln!(
            "note: {}: ignoring {} non-model tensors ({}{})",
            path.display(),
            header.ignored.len(),
            shown.join(", "),
            if header.ignored.len() > 5 { ", ..." } else { "" }
        );
    }
    let mut reader = BufReader::with_capacity(1 << 20, File::open(path).map_err(|e| Error::io(path, e))?);
    let mut bytes = Vec::new();
    let mut tensors = BTreeMap::new();
    let mut problems = Vec::new();
    for e in &header.entries {
        bytes.resize((e.end - e.start) as usize, 0);
        reader.seek(SeekFrom::Start(e.start)).map_err(|e| Error::io(path, e))?;
        reader.read_exact(&mut bytes).map_err(|e| Error::io(path, e))?;
        let want = match opts.dtype {
            LoadDtype::F16Projections if is_f16_projection(&e.name, &e.shape) => LoadDtype::F16,
            LoadDtype::F16Projections => LoadDtype::F32,
            d => d,
        };
        let values = decode(&bytes, e.dtype, want);
        let bad = match &values {
            Values::F32(v) => non_finite(&e.name, v.iter().copied(), ""),
            Values::F16(v) => {
                let converted = e.dtype == FileDtype::F16 || want != LoadDtype::F16;
                non_finite(
                    &e.name,
                    v.iter().map(|h| h.to_f32()),
                    if converted { "" } else { " after conversion to F16" },
                )
            }
        };
        if let Some(p) = bad {
            problems.push(p);
        }
        if !problems.is_empty() {
            continue; // keep scanning to list every bad tensor, upload nothing more
        }
        let t = match values {
            Values::F32(v) => Tensor::from_f32(ctx, &v, e.shape.clone())?,
            Values::F16(v) => Tensor::from_f16(ctx, &v, e.shape.clone())?,
        };
        tensors.insert(e.name.clone(), t);
    }
    if !problems.is_empty() {
        return Err(Error::format(
            path,
            format!("non-finite values in {} tensors:\n  {}", problems.len(), problems.join("\n  ")),
        ));
    }
    Weights::new(header.config, tensors, &path.display().to_string())
}

/// A tensor to write: name, shape and storage dtype; its bytes come from a callback.
#[derive(Clone, Debug)]
pub struct WriteEntry {
    pub name: String,
    pub shape: Vec<usize>,
    pub dtype: FileDtype,
}

/// Writes a safetensors file with `dimer_config` metadata, streaming: `fill(i, buf)` must append
/// the little-endian bytes of entry `i` to `buf` (called in entry order, one tensor in memory at
/// a time). The file appears atomically (`io::write_atomic`): on error `path` is untouched and no
/// temporary file is left.
pub fn write_tensors(
    path: impl AsRef<Path>,
    config: &Config,
    entries: &[WriteEntry],
    mut fill: impl FnMut(usize, &mut Vec<u8>) -> Result<()>,
) -> Result<()> {
    let path = path.as_ref();
    let mut header = serde_json::Map::new();
    let config_json = serde_json::to_string(config).map_err(|e| Error::invalid("write_tensors", e.to_string()))?;
    header.insert("__metadata__".into(), serde_json::json!({ CONFIG_KEY: config_json, "format": "pt" }));
    let mut offset = 0usize;
    let mut names = HashSet::new();
    for e in entries {
        if !names.insert(e.name.as_str()) {
            return Err(Error::invalid(
                "write_tensors",
                format!("{}: tensor `{}` given twice", path.display(), e.name),
            ));
        }
        let len = e.shape.iter().product::<usize>() * e.dtype.size();
        header.insert(
            e.name.clone(),
            serde_json::json!({ "dtype": e.dtype.name(), "shape": e.shape, "data_offsets": [offset, offset + len] }),
        );
        offset += len;
    }
    let mut hbytes = serde_json::to_vec(&header).map_err(|e| Error::invalid("write_tensors", e.to_string()))?;
    while hbytes.len() % 8 != 0 {
        hbytes.push(b' ');
    }
    crate::io::write_atomic(path, |w| {
        w.write_all(&(hbytes.len() as u64).to_le_bytes()).map_err(|e| Error::io(path, e))?;
        w.write_all(&hbytes).map_err(|e| Error::io(path, e))?;
        let mut buf = Vec::new();
        for (i, e) in entries.iter().enumerate() {
            buf.clear();
            fill(i, &mut buf)?;
            let len = e.shape.iter().product::<usize>() * e.dtype.size();
            if buf.len() != len {
                return Err(Error::invalid(
                    "write_tensors",
                    format!("{}: `{}` produced {} bytes, expected {len}", path.display(), e.name, buf.len()),
                ));
            }
            w.write_all(&buf).map_err(|e| Error::io(path, e))?;
        }
        Ok(())
    })
}

/// Appends `values` to `buf` in `dtype`; an error names the tensor if F16 overflows.
pub fn encode_f32(name: &str, values: &[f32], dtype: FileDtype, buf: &mut Vec<u8>) -> Result<()> {
    match dtype {
        FileDtype::F32 => values.iter().for_each(|v| buf.extend_from_slice(&v.to_le_bytes())),
        FileDtype::F16 | FileDtype::BF16 => {
            for (i, &v) in values.iter().enumerate() {
                let bits =
                    if dtype == FileDtype::F16 { f16::from_f32(v).to_bits() } else { bf16::from_f32(v).to_bits() };
                let back = if dtype == FileDtype::F16 {
                    f16::from_bits(bits).to_f32()
                } else {
                    bf16::from_bits(bits).to_f32()
                };
                if v.is_finite() && !back.is_finite() {
                    return Err(Error::invalid(
                        "encode",
                        format!("`{name}`: value {v} at flat index {i} overflows {}", dtype.name()),
                    ));
                }
                buf.extend_from_slice(&bits.to_le_bytes());
            }
        }
    }
    Ok(())
}

/// Saves device weights (tensor by tensor) with their config in the metadata.
pub fn save(path: impl AsRef<Path>, weights: &Weights, dtype: SaveDtype) -> Result<()> {
    let path = path.as_ref();
    let tensors: Vec<(&str, &Tensor)> = weights.iter().collect();
    let mut entries = Vec::with_capacity(tensors.len());
    for (name, t) in &tensors {
        let fd = match (dtype, t.dtype()) {
            (SaveDtype::F32, _) => FileDtype::F32,
            (SaveDtype::F16, _) => FileDtype::F16,
            (SaveDtype::Keep, DType::F32) => FileDtype::F32,
            (SaveDtype::Keep, DType::F16) => FileDtype::F16,
            (SaveDtype::Keep, DType::U32) => {
                return Err(Error::invalid("save", format!("{}: `{name}` is U32, not a weight dtype", path.display())))
            }
        };
        entries.push(WriteEntry { name: name.to_string(), shape: t.dims().to_vec(), dtype: fd });
    }
    write_tensors(path, &weights.config, &entries, |i, buf| {
        let (name, t) = tensors[i];
        let values = t.to_vec_f32()?; // F16 → F32 is exact, so F16 → F16 round-trips bit for bit
        encode_f32(name, &values, entries[i].dtype, buf)
    })
}

/// Host f32 tensors by name: (shape, data).
pub type HostTensors = HashMap<String, (Vec<usize>, Vec<f32>)>;

/// Any safetensors file of f32 tensors, read to the host (no config check): name → (shape, data).
/// LPIPS weights and the trainer's optimizer state use it.
pub fn read_f32(path: &Path) -> Result<HostTensors> {
    let fmt = |msg: String| Error::format(path, msg);
    let bytes = std::fs::read(path).map_err(|source| Error::io(path, source))?;
    if bytes.len() < 8 {
        return Err(fmt("truncated safetensors file (no header length)".into()));
    }
    let hlen = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    if 8 + hlen > bytes.len() {
        return Err(fmt(format!("header length {hlen} runs past the {}-byte file", bytes.len())));
    }
    let header: serde_json::Value =
        serde_json::from_slice(&bytes[8..8 + hlen]).map_err(|e| fmt(format!("bad safetensors header: {e}")))?;
    let obj = header.as_object().ok_or_else(|| fmt("safetensors header is not an object".into()))?;
    let data = &bytes[8 + hlen..];
    let mut out = HashMap::new();
    for (name, v) in obj {
        if name == "__metadata__" {
            continue;
        }
        let dtype = v["dtype"].as_str().unwrap_or("");
        if dtype != "F32" {
            return Err(fmt(format!("tensor `{name}` has dtype `{dtype}`, expected F32")));
        }
        let shape: Vec<usize> = v["shape"]
            .as_array()
            .ok_or_else(|| fmt(format!("tensor `{name}` has no shape")))?
            .iter()
            .map(|d| d.as_u64().map(|d| d as usize))
            .collect::<Option<_>>()
            .ok_or_else(|| fmt(format!("tensor `{name}` has a bad shape")))?;
        let offs = v["data_offsets"].as_array().ok_or_else(|| fmt(format!("tensor `{name}` has no data_offsets")))?;
        let (s, e) = match (offs.first().and_then(|x| x.as_u64()), offs.get(1).and_then(|x| x.as_u64())) {
            (Some(s), Some(e)) => (s as usize, e as usize),
            _ => return Err(fmt(format!("tensor `{name}` has bad data_offsets"))),
        };
        let numel: usize = shape.iter().product();
        if e < s || e > data.len() || e - s != 4 * numel {
            return Err(fmt(format!(
                "tensor `{name}`: data_offsets [{s}, {e}) do not hold {numel} f32 in {} bytes",
                data.len()
            )));
        }
        let vals = data[s..e].chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
        out.insert(name.clone(), (shape, vals));
    }
    Ok(out)
}
