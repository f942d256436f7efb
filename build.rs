//! Compiles the gRPC API with a vendored protoc, so a fresh machine needs no system package.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protoc = protoc_bin_vendored::protoc_bin_path()?;
    // SAFETY: build scripts are single-threaded; prost-build reads PROTOC.
    unsafe { std::env::set_var("PROTOC", protoc) };
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    tonic_prost_build::configure()
        // decode failures are INVALID_ARGUMENT (src/api/codec.rs)
        .codec_path("crate::api::codec::Codec")
        .file_descriptor_set_path(out.join("overlapd_descriptor.bin"))
        .compile_protos(&["proto/overlapd/v1/overlapd.proto"], &["proto"])?;
    println!("cargo:rerun-if-changed=proto");
    Ok(())
}
