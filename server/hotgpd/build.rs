//! Generates the wire types from proto/hotgp.proto with protox (pure Rust), so no system
//! protoc is needed, and stamps the build with the commit it came from (`HOTGPD_BUILD`),
//! which `hotgpd --version`, health and every status reply report so that a run records
//! the server it ran against.
use std::process::Command;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "../../proto/hotgp.proto";
    println!("cargo:rerun-if-changed={proto}");
    let fds = protox::compile([proto], ["../../proto"])?;
    prost_build::Config::new().compile_fds(fds)?;
    println!("cargo:rustc-env=HOTGPD_BUILD={}", build_id());
    Ok(())
}

/// `<commit>` or `<commit>-dirty` (server sources differ from it), `$HOTGPD_BUILD` when set
/// (builds without a git checkout, such as a container's), else `unknown`.
fn build_id() -> String {
    println!("cargo:rerun-if-env-changed=HOTGPD_BUILD");
    if let Ok(given) = std::env::var("HOTGPD_BUILD") {
        return given;
    }
    let git = |args: &[&str]| -> Option<String> {
        let out = Command::new("git").args(args).current_dir("../..").output().ok()?;
        out.status
            .success()
            .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
    };
    let Some(commit) = git(&["rev-parse", "HEAD"]) else {
        return "unknown".to_string();
    };
    // Rerun when HEAD moves or the index changes; source edits rebuild the crate anyway.
    for file in ["HEAD", "index"] {
        if let Some(path) = git(&["rev-parse", "--git-path", file]) {
            let path = std::path::Path::new(&path);
            let path = if path.is_absolute() {
                path.to_path_buf()
            } else {
                std::path::Path::new("../..").join(path)
            };
            println!("cargo:rerun-if-changed={}", path.display());
        }
    }
    for dir in ["server", "proto"] {
        println!("cargo:rerun-if-changed=../../{dir}");
    }
    let sources = ["server", "proto", "Cargo.toml", "Cargo.lock"];
    let mut args = vec!["status", "--porcelain", "--untracked-files=no", "--"];
    args.extend(sources);
    match git(&args) {
        Some(changes) if changes.is_empty() => commit,
        Some(_) => format!("{commit}-dirty"),
        None => commit,
    }
}
