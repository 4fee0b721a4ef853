fn main() {
    std::process::exit(dimer::cli::run());
}
