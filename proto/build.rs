//! Compiles `stance/v1/stance.proto` with protox (a pure-Rust protoc: no system protoc),
//! generates the tonic server and client, and writes the encoded descriptor set that the
//! server's reflection service publishes.

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "stance/v1/stance.proto";
    println!("cargo:rerun-if-changed={proto}");
    let descriptors = protox::compile([proto], ["."])?;
    let out_dir = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(
        out_dir.join("stance_v1_descriptor.bin"),
        descriptors.encode_to_vec(),
    )?;
    // Malformed requests are INVALID_ARGUMENT (see src/codec.rs), not tonic's INTERNAL.
    tonic_prost_build::configure()
        .codec_path("crate::codec::StrictCodec")
        .compile_fds(descriptors)?;
    Ok(())
}
