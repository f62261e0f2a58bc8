//! `glimpse-worker`: a stateless worker process.
fn main() -> std::process::ExitCode {
    glimpse_worker::daemon::main()
}
