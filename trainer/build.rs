use std::path::PathBuf;

fn main() {
    build_rpath::bake(&["DEP_TCH_LIBTORCH_LIB", "MUJOCO_DYNAMIC_LINK_DIR", "ILQ_HDF5_LIB_DIR"]);
    onnx_bindings();
    commit();
    // The default cache of ILQ's pre-trained stages: this checkout's .cache/pretrained.
    println!("cargo::rerun-if-env-changed=ILQ_PRETRAINED_CACHE");
    if let Ok(dir) = std::env::var("ILQ_PRETRAINED_CACHE") {
        println!("cargo::rustc-env=ILQ_DEFAULT_PRETRAINED_CACHE={dir}");
    }
}

/// Rust types for ONNX's protobuf schema, compiled from the onnx.proto that tools/setup unpacks
/// (protox is a protobuf compiler in Rust: no protoc needed).
fn onnx_bindings() {
    println!("cargo::rerun-if-env-changed=ILQ_ONNX_PROTO");
    let proto = PathBuf::from(std::env::var("ILQ_ONNX_PROTO").expect("ILQ_ONNX_PROTO is set by .cargo/config.toml"));
    println!("cargo::rerun-if-changed={}", proto.display());
    let dir = proto.parent().expect("onnx.proto has a folder");
    let fds = protox::compile([&proto], [dir]).unwrap_or_else(|e| panic!("{}: {e} (run tools/setup)", proto.display()));
    prost_build::Config::new().compile_fds(fds).expect("prost generates the ONNX types");
}

/// The commit the binary was built from, for the metadata of exported files.
fn commit() {
    let git = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.git");
    for f in ["HEAD", "refs/heads", "index"] {
        println!("cargo::rerun-if-changed={}", git.join(f).display());
    }
    let git_out = |args: &[&str]| {
        let out = std::process::Command::new("git").arg("-C").arg(git.parent().expect("the repository root")).args(args).output();
        out.ok().filter(|o| o.status.success()).map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    // Edits to the code make a build "-dirty"; results/ and models/ do not: the background runs
    // rewrite them all the time, and they are what a build produces, not what it is.
    let dirty = git_out(&["status", "--porcelain", "--untracked-files=no", "--", ".", ":(exclude)results", ":(exclude)models"]).is_some_and(|s| !s.is_empty());
    let commit = git_out(&["rev-parse", "--short=12", "HEAD"]).map(|c| if dirty { c + "-dirty" } else { c });
    println!("cargo::rustc-env=ILQ_GIT_COMMIT={}", commit.unwrap_or_else(|| "unknown".into()));
}
