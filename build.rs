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
    std::fs::write(out_dir.join(format!("{}.spv", v.name)), art.as_binary_u8()).map_err(|e| e.to_string())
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
    code.push_str("        }\n    }\n}\n");
    std::fs::write(out_dir.join("shaders.rs"), code).unwrap();
}
