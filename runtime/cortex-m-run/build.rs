//! Puts memory.x where cortex-m-rt's link.x finds it, links libilq_capi.a from
//! `ILQ_CAPI_LIB_DIR` (tools/build-cortex-m builds it), and rebuilds when either changes.
fn main() {
    let capi = std::env::var("ILQ_CAPI_LIB_DIR").expect("ILQ_CAPI_LIB_DIR: the folder of libilq_capi.a (tools/cortex-m-run sets it)");
    println!("cargo:rustc-link-search=native={capi}");
    println!("cargo:rustc-link-lib=static=ilq_capi");
    println!("cargo:rerun-if-env-changed=ILQ_CAPI_LIB_DIR");
    println!("cargo:rerun-if-changed={capi}/libilq_capi.a");
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR").unwrap());
    std::fs::copy("memory.x", out.join("memory.x")).unwrap();
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rerun-if-changed=memory.x");
    println!("cargo:rerun-if-env-changed=ILQ_POLICY");
}
