// Compiles the protos with protox (pure Rust, no protoc) and keeps the FileDescriptorSet: it
// serves gRPC reflection and is the protobuf schema written into MCAP files.
use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos = [
        "proto/warden/v1/transition.proto",
        "proto/warden/v1/dataset.proto",
        "proto/warden/v1/job.proto",
        "proto/warden/v1/policy.proto",
    ];
    for p in &protos {
        println!("cargo:rerun-if-changed={p}");
    }
    let fds = protox::compile(protos, ["proto"])?;
    let transition = protox::compile([protos[0]], ["proto"])?;
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("warden_descriptor.bin"), fds.encode_to_vec())?;
    std::fs::write(out.join("transition_descriptor.bin"), transition.encode_to_vec())?;
    tonic_prost_build::configure().compile_fds(fds)?;
    Ok(())
}
