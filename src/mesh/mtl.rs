//! Wavefront MTL: `newmtl`, `Kd` (linear base colour), `d` / `Tr` (opacity), `map_Kd` (base-colour
//! texture, options such as `-s 1 1 1` or `-bm 1` skipped), `Pm` / `Pr` (PBR extension:
//! metallic, roughness) and their maps `map_Pm` / `map_Pr` (grey images, linear). Other
//! statements are ignored.

use crate::{Error, Result};
use std::path::Path;

/// One `newmtl` block as written in the file.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MtlMaterial {
    pub name: String,
    pub kd: Option<[f32; 3]>,
    pub d: Option<f32>,
    /// The `map_Kd` file name as written (relative to the MTL file's folder).
    pub map_kd: Option<String>,
    pub metallic: Option<f32>,
    pub roughness: Option<f32>,
    /// The `map_Pm` (metallic) and `map_Pr` (roughness) file names as written.
    pub map_pm: Option<String>,
    pub map_pr: Option<String>,
}

/// Parses MTL text; `path` names the file in errors.
pub fn parse(text: &str, path: &Path) -> Result<Vec<MtlMaterial>> {
    let err = |line: usize, msg: String| Error::format(path, format!("line {line}: {msg}"));
    let mut out: Vec<MtlMaterial> = Vec::new();
    for (ln, raw) in text.lines().enumerate() {
        let line = ln + 1;
        let l = raw.split('#').next().unwrap_or("").trim();
        let mut it = l.split_whitespace();
        let Some(key) = it.next() else { continue };
        let rest: Vec<&str> = it.collect();
        let num = |s: &str| -> Result<f32> {
            s.parse::<f32>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| err(line, format!("bad number `{s}` in `{l}`")))
        };
        if key == "newmtl" {
            out.push(MtlMaterial { name: rest.join(" "), ..Default::default() });
            continue;
        }
        let Some(cur) = out.last_mut() else {
            if matches!(key, "Kd" | "d" | "Tr" | "map_Kd" | "Pm" | "Pr" | "map_Pm" | "map_Pr") {
                return Err(err(line, format!("`{key}` before any `newmtl`")));
            }
            continue;
        };
        match key {
            "Kd" => {
                if rest.first() == Some(&"spectral") || rest.first() == Some(&"xyz") {
                    continue;
                }
                let v: Vec<f32> = rest.iter().map(|s| num(s)).collect::<Result<_>>()?;
                cur.kd = Some(match v.len() {
                    1 => [v[0]; 3],
                    3 => [v[0], v[1], v[2]],
                    n => return Err(err(line, format!("Kd with {n} values"))),
                });
            }
            "d" => cur.d = Some(num(rest.last().ok_or_else(|| err(line, "`d` without a value".into()))?)?),
            "Tr" => cur.d = Some(1.0 - num(rest.first().ok_or_else(|| err(line, "`Tr` without a value".into()))?)?),
            "Pm" => cur.metallic = Some(num(rest.first().ok_or_else(|| err(line, "`Pm` without a value".into()))?)?),
            "Pr" => cur.roughness = Some(num(rest.first().ok_or_else(|| err(line, "`Pr` without a value".into()))?)?),
            "map_Kd" | "map_Pm" | "map_Pr" => {
                let file = map_file(&rest);
                if file.is_empty() {
                    return Err(err(line, format!("`{key}` without a file name")));
                }
                let slot = match key {
                    "map_Kd" => &mut cur.map_kd,
                    "map_Pm" => &mut cur.map_pm,
                    _ => &mut cur.map_pr,
                };
                *slot = Some(file);
            }
            _ => {}
        }
    }
    Ok(out)
}

/// The file name of a `map_*` statement: options (`-o u v w`, `-bm 1`, `-clamp on`...) skipped,
/// the rest joined with spaces, backslashes turned into slashes.
fn map_file(args: &[&str]) -> String {
    let mut i = 0;
    while i < args.len() && args[i].starts_with('-') && args[i].len() > 1 && args[i].parse::<f32>().is_err() {
        let max = match args[i] {
            "-o" | "-s" | "-t" => 3,
            "-mm" => 2,
            _ => 1,
        };
        i += 1;
        let mut taken = 0;
        while taken < max && i < args.len() - 1 {
            let a = args[i];
            let is_arg = a.parse::<f32>().is_ok() || matches!(a, "on" | "off" | "r" | "g" | "b" | "m" | "l" | "z");
            if !is_arg {
                break;
            }
            i += 1;
            taken += 1;
        }
    }
    args[i.min(args.len())..].join(" ").replace('\\', "/")
}
