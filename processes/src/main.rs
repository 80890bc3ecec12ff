fn main() -> std::process::ExitCode {
    gatelight::cli::main()
}
