fn main() {
    build_rpath::bake(&["MUJOCO_DYNAMIC_LINK_DIR"]);
    // The default MJCF folder, so binaries find the models with no environment variables.
    println!("cargo::rerun-if-env-changed=ILQ_MJCF_DIR");
    if let Ok(dir) = std::env::var("ILQ_MJCF_DIR") {
        println!("cargo::rustc-env=ILQ_DEFAULT_MJCF_DIR={dir}");
    }
    // ONNX Runtime is loaded at run time (ort's load-dynamic); default to the one in .deps.
    println!("cargo::rerun-if-env-changed=ILQ_ORT_DYLIB");
    if let Ok(lib) = std::env::var("ILQ_ORT_DYLIB") {
        println!("cargo::rustc-env=ILQ_DEFAULT_ORT_DYLIB={lib}");
    }
}
