//! The worker process (being written).

/// Entry point of `glimpse-worker`.
pub fn main() -> std::process::ExitCode {
    eprintln!("glimpse-worker: not built yet");
    std::process::ExitCode::FAILURE
}
