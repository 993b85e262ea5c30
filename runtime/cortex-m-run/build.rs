//! Writes memory.x where cortex-m-rt's link.x finds it (qemu's mps2-an386: the image in SSRAM1
//! at 0, data in SSRAM2/3 at 0x20000000; the image region `ILQ_FLASH_KB` long, default the
//! board's 4096, so a smaller part's flash is a link that fails when the policy does not fit),
//! links libilq_capi.a from `ILQ_CAPI_LIB_DIR` (tools/build-cortex-m builds it), and rebuilds
//! when either changes.
fn main() {
    let capi = std::env::var("ILQ_CAPI_LIB_DIR").expect("ILQ_CAPI_LIB_DIR: the folder of libilq_capi.a (tools/cortex-m-run sets it)");
    println!("cargo:rustc-link-search=native={capi}");
    println!("cargo:rustc-link-lib=static=ilq_capi");
    println!("cargo:rerun-if-env-changed=ILQ_CAPI_LIB_DIR");
    println!("cargo:rerun-if-changed={capi}/libilq_capi.a");
    let flash_kb: u32 = std::env::var("ILQ_FLASH_KB").map_or(4096, |v| v.parse().expect("ILQ_FLASH_KB: a size in KiB"));
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR").unwrap());
    let memory = format!("MEMORY\n{{\n  FLASH : ORIGIN = 0x00000000, LENGTH = {flash_kb}K\n  RAM : ORIGIN = 0x20000000, LENGTH = 4M\n}}\n");
    std::fs::write(out.join("memory.x"), memory).unwrap();
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rerun-if-env-changed=ILQ_FLASH_KB");
    println!("cargo:rerun-if-env-changed=ILQ_POLICY");
}
