// Debian bookworm's libshaderc_combined.a holds only shaderc's own objects, and libshaderc.so.1
// leaves glslang/SPIRV-Tools symbols undefined, so we link the static archives explicitly.
// Link directives from a library's build script reach every artifact that links the library,
// dimer's build script included (see ../../../shared/design/vulkan-compute.md §2 for the route).
fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-env-changed=SHADERC_LIB_DIR");
    let dir = std::env::var("SHADERC_LIB_DIR").unwrap_or_else(|_| "/usr/lib/x86_64-linux-gnu".into());
    let probe = std::path::Path::new(&dir).join("libglslang.a");
    if !probe.exists() {
        println!(
            "cargo:warning=shaderc-static: {} not found; run tools/setup.sh (apt: libshaderc-dev glslang-dev spirv-tools)",
            probe.display()
        );
    }
    println!("cargo:rustc-link-search=native={dir}");
    for l in [
        "glslang",
        "MachineIndependent",
        "GenericCodeGen",
        "OSDependent",
        "OGLCompiler",
        "SPIRV",
        "HLSL",
        "SPIRV-Tools-opt",
        "SPIRV-Tools",
        "glslang-default-resource-limits",
    ] {
        println!("cargo:rustc-link-lib=static={l}");
    }
}
