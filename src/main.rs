fn main() {
    // Before any thread exists (it changes the environment): see its doc.
    dimer::gpu::default_lavapipe_threads();
    std::process::exit(dimer::cli::run());
}
