//! Generates the wire types from proto/hotgp.proto with protox (pure Rust), so no system
//! protoc is needed.
fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "../../proto/hotgp.proto";
    println!("cargo:rerun-if-changed={proto}");
    let fds = protox::compile([proto], ["../../proto"])?;
    prost_build::Config::new().compile_fds(fds)?;
    Ok(())
}
