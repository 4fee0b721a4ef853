//! Compiles every `glsl/*.comp` to SPIR-V with shaderc (static glslang, see tools/shaderc-static)
//! and generates `enum Shader` with the embedded words.
//!
//! Variants are declared at the top of each shader, one line each:
//! `//! variant gemm_f32 T=float ACC_T=float` — a name and the `#define`s it is compiled with.
//! A shader without such lines has one variant named after its file stem. Shader errors fail the
//! build with the file and line that glslang reports.

use shaderc_static::shaderc;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

struct Variant {
    name: String,
    file: PathBuf,
    defines: Vec<(String, String)>,
}

fn camel(name: &str) -> String {
    name.split('_')
        .map(|w| {
            let mut c = w.chars();
            match c.next() {
                Some(f) => f.to_ascii_uppercase().to_string() + c.as_str(),
                None => String::new(),
            }
        })
        .collect()
}

fn variants_of(path: &Path) -> Vec<Variant> {
    let src = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let stem = path.file_stem().unwrap().to_string_lossy().to_string();
    let mut out = Vec::new();
    for (i, line) in src.lines().enumerate() {
        let Some(rest) = line.trim().strip_prefix("//! variant ") else { continue };
        let mut parts = rest.split_whitespace();
        let name = parts.next().unwrap_or_else(|| panic!("{}:{}: variant needs a name", path.display(), i + 1));
        let defines = parts
            .map(|kv| match kv.split_once('=') {
                Some((k, v)) => (k.to_string(), v.to_string()),
                None => (kv.to_string(), "1".to_string()),
            })
            .collect();
        out.push(Variant { name: name.to_string(), file: path.to_path_buf(), defines });
    }
    if out.is_empty() {
        out.push(Variant { name: stem, file: path.to_path_buf(), defines: vec![] });
    }
    out
}

fn compile(v: &Variant, root: &Path, out_dir: &Path) -> Result<(), String> {
    let compiler = shaderc::Compiler::new().map_err(|e| e.to_string())?;
    let mut opts = shaderc::CompileOptions::new().map_err(|e| e.to_string())?;
    opts.set_target_env(shaderc::TargetEnv::Vulkan, shaderc::EnvVersion::Vulkan1_2 as u32);
    opts.set_target_spirv(shaderc::SpirvVersion::V1_5);
    opts.set_optimization_level(shaderc::OptimizationLevel::Performance);
    opts.set_warnings_as_errors();
    for (k, val) in &v.defines {
        opts.add_macro_definition(k, Some(val));
    }
    let inc_dir = root.join("glsl/include");
    opts.set_include_callback(move |name, _ty, _from, _depth| {
        let p = inc_dir.join(name);
        let content = std::fs::read_to_string(&p).map_err(|e| format!("{}: {e}", p.display()))?;
        Ok(shaderc::ResolvedInclude { resolved_name: format!("glsl/include/{name}"), content })
    });
    let src = std::fs::read_to_string(&v.file).map_err(|e| e.to_string())?;
    let rel = v.file.strip_prefix(root).unwrap_or(&v.file).display().to_string();
    let art = compiler
        .compile_into_spirv(&src, shaderc::ShaderKind::Compute, &rel, "main", Some(&opts))
        .map_err(|e| format!("variant `{}` of {rel}:\n{e}", v.name))?;
    std::fs::write(out_dir.join(format!("{}.spv", v.name)), art.as_binary_u8()).map_err(|e| e.to_string())?;
    // The optimiser strips member names; an unoptimised compile keeps them for `push_block`
    // (offsets are assigned by the front end, so both modules lay the block out alike).
    opts.set_optimization_level(shaderc::OptimizationLevel::Zero);
    let names = compiler
        .compile_into_spirv(&src, shaderc::ShaderKind::Compute, &rel, "main", Some(&opts))
        .map_err(|e| format!("variant `{}` of {rel}:\n{e}", v.name))?;
    std::fs::write(out_dir.join(format!("{}.reflect.spv", v.name)), names.as_binary_u8()).map_err(|e| e.to_string())
}

/// One member of a push-constant block as the SPIR-V declares it.
struct Member {
    name: String,
    offset: u32,
    size: u32,
}

/// Reads the push-constant block of a compiled variant: its members (name, byte offset, byte size)
/// in declaration order, or `None` when the variant declares no push constants. The size of a
/// member follows the SPIR-V types: scalars and vectors by width, arrays by `ArrayStride` (or
/// element size) × length, physical-storage-buffer pointers (GLSL `buffer_reference`) 8 bytes,
/// nested structs by their last member's end.
fn push_block(words: &[u32]) -> Result<Option<Vec<Member>>, String> {
    use std::collections::HashMap;
    const OP_NAME: u32 = 5;
    const OP_MEMBER_NAME: u32 = 6;
    const OP_TYPE_INT: u32 = 21;
    const OP_TYPE_FLOAT: u32 = 22;
    const OP_TYPE_VECTOR: u32 = 23;
    const OP_TYPE_ARRAY: u32 = 28;
    const OP_TYPE_STRUCT: u32 = 30;
    const OP_TYPE_POINTER: u32 = 32;
    const OP_TYPE_FORWARD_POINTER: u32 = 39;
    const OP_CONSTANT: u32 = 43;
    const OP_VARIABLE: u32 = 59;
    const OP_DECORATE: u32 = 71;
    const OP_MEMBER_DECORATE: u32 = 72;
    const SC_PUSH_CONSTANT: u32 = 9;
    const SC_PHYSICAL_STORAGE_BUFFER: u32 = 5349;
    const DEC_ARRAY_STRIDE: u32 = 6;
    const DEC_OFFSET: u32 = 35;
    #[derive(Clone)]
    enum Ty {
        Scalar(u32),
        Vector(u32, u32),
        Array(u32, u32),
        Struct(Vec<u32>),
        Pointer(u32, u32),
    }
    fn string(w: &[u32]) -> String {
        let bytes: Vec<u8> = w.iter().flat_map(|x| x.to_le_bytes()).take_while(|&b| b != 0).collect();
        String::from_utf8_lossy(&bytes).into_owned()
    }
    if words.len() < 5 || words[0] != 0x0723_0203 {
        return Err("not a SPIR-V module".into());
    }
    let mut types: HashMap<u32, Ty> = HashMap::new();
    let mut consts: HashMap<u32, u32> = HashMap::new();
    let mut member_names: HashMap<(u32, u32), String> = HashMap::new();
    let mut offsets: HashMap<(u32, u32), u32> = HashMap::new();
    let mut strides: HashMap<u32, u32> = HashMap::new();
    let mut push_ptr = None;
    let mut i = 5;
    while i < words.len() {
        let (op, wc) = (words[i] & 0xffff, (words[i] >> 16) as usize);
        if wc == 0 || i + wc > words.len() {
            return Err(format!("malformed instruction at word {i}"));
        }
        let a = &words[i + 1..i + wc];
        match op {
            OP_NAME => {}
            OP_MEMBER_NAME => {
                member_names.insert((a[0], a[1]), string(&a[2..]));
            }
            OP_TYPE_INT | OP_TYPE_FLOAT => {
                types.insert(a[0], Ty::Scalar(a[1] / 8));
            }
            OP_TYPE_VECTOR => {
                types.insert(a[0], Ty::Vector(a[1], a[2]));
            }
            OP_TYPE_ARRAY => {
                types.insert(a[0], Ty::Array(a[1], a[2]));
            }
            OP_TYPE_STRUCT => {
                types.insert(a[0], Ty::Struct(a[1..].to_vec()));
            }
            OP_TYPE_POINTER => {
                types.insert(a[0], Ty::Pointer(a[1], a[2]));
            }
            OP_TYPE_FORWARD_POINTER => {}
            OP_CONSTANT => {
                consts.insert(a[1], a[2]);
            }
            OP_VARIABLE if a[2] == SC_PUSH_CONSTANT => push_ptr = Some(a[0]),
            OP_DECORATE if a[1] == DEC_ARRAY_STRIDE => {
                strides.insert(a[0], a[2]);
            }
            OP_MEMBER_DECORATE if a[2] == DEC_OFFSET => {
                offsets.insert((a[0], a[1]), a[3]);
            }
            _ => {}
        }
        i += wc;
    }
    let Some(ptr) = push_ptr else { return Ok(None) };
    fn size_of(
        id: u32,
        types: &HashMap<u32, Ty>,
        consts: &HashMap<u32, u32>,
        strides: &HashMap<u32, u32>,
        offsets: &HashMap<(u32, u32), u32>,
    ) -> Result<u32, String> {
        Ok(match types.get(&id).ok_or(format!("type %{id} not found"))? {
            Ty::Scalar(b) => *b,
            Ty::Vector(c, n) => size_of(*c, types, consts, strides, offsets)? * n,
            Ty::Array(e, len) => {
                let n = *consts.get(len).ok_or(format!("array length %{len} is not a constant"))?;
                let stride = match strides.get(&id) {
                    Some(s) => *s,
                    None => size_of(*e, types, consts, strides, offsets)?,
                };
                stride * n
            }
            Ty::Pointer(sc, _) if *sc == SC_PHYSICAL_STORAGE_BUFFER => 8,
            Ty::Pointer(..) => return Err(format!("pointer %{id} in a push block is not a buffer reference")),
            Ty::Struct(ms) => {
                let mut end = 0;
                for (k, m) in ms.iter().enumerate() {
                    let off = *offsets.get(&(id, k as u32)).ok_or(format!("member {k} of %{id} has no Offset"))?;
                    end = end.max(off + size_of(*m, types, consts, strides, offsets)?);
                }
                end
            }
        })
    }
    let Some(Ty::Pointer(_, block)) = types.get(&ptr).cloned() else {
        return Err("push-constant variable without a pointer type".into());
    };
    let Some(Ty::Struct(ms)) = types.get(&block).cloned() else {
        return Err("push-constant block is not a struct".into());
    };
    ms.iter()
        .enumerate()
        .map(|(k, m)| {
            let k = k as u32;
            Ok(Member {
                name: member_names.get(&(block, k)).cloned().unwrap_or_default(),
                offset: *offsets.get(&(block, k)).ok_or(format!("push member {k} has no Offset"))?,
                size: size_of(*m, &types, &consts, &strides, &offsets)?,
            })
        })
        .collect::<Result<Vec<_>, String>>()
        .map(Some)
}

/// `pub mod codes` with a `u32` constant for every `#define NAME VALUEu` of the shared code table.
fn codes(path: &Path) -> String {
    let src = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut out = String::from(
        "\n/// Operation codes shared with the shaders, read by build.rs from glsl/include/codes.glsl.\npub mod codes {\n",
    );
    for (i, line) in src.lines().enumerate() {
        let Some(rest) = line.trim().strip_prefix("#define ") else { continue };
        let mut parts = rest.split_whitespace();
        let (Some(name), value) = (parts.next(), parts.next()) else { continue };
        let Some(value) = value else { continue }; // include guard
        let v: u32 = value
            .strip_suffix('u')
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("{}:{}: `{value}` is not an unsigned literal like 3u", path.display(), i + 1));
        writeln!(out, "    pub const {name}: u32 = {v};").unwrap();
    }
    out.push_str("}\n");
    out
}

fn main() {
    let root = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap());
    let out_dir = PathBuf::from(std::env::var("OUT_DIR").unwrap());
    println!("cargo:rerun-if-changed=glsl");
    let mut files: Vec<PathBuf> = std::fs::read_dir(root.join("glsl"))
        .expect("glsl/ folder")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "comp"))
        .collect();
    files.sort();
    for p in &files {
        println!("cargo:rerun-if-changed={}", p.display());
    }
    for e in std::fs::read_dir(root.join("glsl/include")).expect("glsl/include/ folder").flatten() {
        println!("cargo:rerun-if-changed={}", e.path().display());
    }
    let variants: Vec<Variant> = files.iter().flat_map(|p| variants_of(p)).collect();
    let mut seen = std::collections::HashSet::new();
    for v in &variants {
        assert!(seen.insert(v.name.clone()), "duplicate shader variant name `{}`", v.name);
    }
    // Compile on all cores; glslang is the slow part of the build.
    let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(2);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let errors = std::sync::Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let Some(v) = variants.get(i) else { break };
                if let Err(e) = compile(v, &root, &out_dir) {
                    errors.lock().unwrap().push(e);
                }
            });
        }
    });
    let errors = errors.into_inner().unwrap();
    if !errors.is_empty() {
        panic!("shader compilation failed:\n{}", errors.join("\n"));
    }
    let mut code = String::new();
    code.push_str("/// Every compiled shader variant (generated by build.rs from the `//! variant` lines in glsl/).\n");
    code.push_str("#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]\npub enum Shader {\n");
    for v in &variants {
        writeln!(code, "    {},", camel(&v.name)).unwrap();
    }
    code.push_str("}\n\nimpl Shader {\n    pub const ALL: &'static [Shader] = &[\n");
    for v in &variants {
        writeln!(code, "        Shader::{},", camel(&v.name)).unwrap();
    }
    code.push_str("    ];\n\n    /// The variant's name, as in the profiler table.\n    pub fn name(self) -> &'static str {\n        match self {\n");
    for v in &variants {
        writeln!(code, "            Shader::{} => \"{}\",", camel(&v.name), v.name).unwrap();
    }
    code.push_str("        }\n    }\n\n    /// The GLSL file the variant is compiled from.\n    pub fn source(self) -> &'static str {\n        match self {\n");
    for v in &variants {
        let rel = v.file.strip_prefix(&root).unwrap().display().to_string();
        writeln!(code, "            Shader::{} => \"{}\",", camel(&v.name), rel).unwrap();
    }
    code.push_str("        }\n    }\n\n    /// SPIR-V bytes (little-endian words).\n    pub fn spirv(self) -> &'static [u8] {\n        match self {\n");
    for v in &variants {
        writeln!(
            code,
            "            Shader::{} => include_bytes!(concat!(env!(\"OUT_DIR\"), \"/{}.spv\")),",
            camel(&v.name),
            v.name
        )
        .unwrap();
    }
    code.push_str("        }\n    }\n\n");
    code.push_str("    /// The push-constant block's members (name, byte offset, byte size) as the compiled SPIR-V\n");
    code.push_str("    /// declares them (read by build.rs); empty when the variant has none.\n");
    code.push_str("    pub fn push_members(self) -> &'static [(&'static str, u32, u32)] {\n        match self {\n");
    for v in &variants {
        let path = out_dir.join(format!("{}.reflect.spv", v.name));
        let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let words: Vec<u32> = bytes.chunks_exact(4).map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        let members = push_block(&words).unwrap_or_else(|e| panic!("variant `{}`: push block: {e}", v.name));
        let list: Vec<String> =
            members.unwrap_or_default().iter().map(|m| format!("(\"{}\", {}, {})", m.name, m.offset, m.size)).collect();
        writeln!(code, "            Shader::{} => &[{}],", camel(&v.name), list.join(", ")).unwrap();
    }
    code.push_str("        }\n    }\n}\n");
    code.push_str(&codes(&root.join("glsl/include/codes.glsl")));
    std::fs::write(out_dir.join("shaders.rs"), code).unwrap();
}
