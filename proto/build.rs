//! Compiles `proto/*.proto` with a vendored `protoc`, so a fresh machine needs no system package.
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protoc = protoc_bin_vendored::protoc_bin_path()?;
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    let mut config = tonic_prost_build::Config::new();
    config.protoc_executable(protoc);
    tonic_prost_build::configure()
        .file_descriptor_set_path(out_dir.join("glimpse_descriptor.bin"))
        .compile_with_config(config, &["proto/glimpse.proto"], &["proto"])?;
    println!("cargo:rerun-if-changed=proto/glimpse.proto");
    Ok(())
}
