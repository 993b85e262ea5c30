//! The policy core on an emulated Cortex-M4F (tools/cortex-m-run builds the firmware and fetches
//! qemu): its actions on the fixed observations equal the host's to 1e-5, the forward pass's
//! stack stays within 4 KB. Runs when the firmware and qemu are there; says it was skipped when
//! not (building them takes Debian's toolchain, about 300 MB, so CI does not).

use std::path::Path;
use std::process::Command;

#[test]
fn the_cortex_m4_firmware_computes_the_hosts_actions() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let qemu_root = root.join(".deps/qemu");
    let qemu = qemu_root.join("usr/bin/qemu-system-arm");
    let elf = root.join("target/cortex-m/thumbv7em-none-eabihf/release/ilq-cortex-m-run");
    if !qemu.exists() || !elf.exists() {
        eprintln!("SKIPPED: no {} or {} (tools/cortex-m-run builds them)", qemu.display(), elf.display());
        return;
    }
    let libs = format!("{}:{}", qemu_root.join("usr/lib/x86_64-linux-gnu").display(), qemu_root.join("lib/x86_64-linux-gnu").display());
    let out = Command::new(&qemu)
        .args(["-machine", "mps2-an386", "-cpu", "cortex-m4", "-nographic", "-monitor", "none", "-serial", "none"])
        .args(["-semihosting-config", "enable=on,target=native", "-icount", "shift=0", "-kernel"])
        .arg(&elf)
        .env("LD_LIBRARY_PATH", libs)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success() && text.trim_end().ends_with("done"), "qemu: {}\n{text}", String::from_utf8_lossy(&out.stderr));
    let field = |key: &str| text.lines().find_map(|l| l.strip_prefix(key)?.strip_prefix(' ')).unwrap_or_else(|| panic!("no `{key}` line:\n{text}"));

    // The policy tools/cortex-m-run built into the firmware (any weight format).
    let path = root.join("target/cortex-m/policy.safetensors");
    assert_eq!(
        field("policy_bytes").parse::<u64>().unwrap(),
        std::fs::metadata(&path).unwrap().len(),
        "the firmware holds another policy: rerun tools/cortex-m-run"
    );
    let env: ilq_sim::EnvKind = ilq_sim::backends::exported_metadata(&path).unwrap()["env"].parse().unwrap();
    let runtime = ilq_sim::backends::RuntimePolicy::load(&path, env).unwrap();
    let policy = runtime.core().clone().with_kernel(ilq_core::Kernel::Scalar).unwrap();
    let (o, a) = (policy.obs_dim(), policy.act_dim());
    let mut compared = 0;
    for line in text.lines().filter_map(|l| l.strip_prefix("action ")) {
        let mut parts = line.split_whitespace();
        let j: usize = parts.next().unwrap().parse().unwrap();
        let device: Vec<f32> = parts.map(|h| f32::from_bits(u32::from_str_radix(h, 16).unwrap())).collect();
        let obs: Vec<f32> = (0..o).map(|i| (((j * o + i) as u32).wrapping_mul(2_654_435_761) % 1000) as f32 / 250.0 - 2.0).collect();
        let mut host = vec![0.0f32; a];
        policy.forward(&obs, &mut host).unwrap();
        assert_eq!(device.len(), a);
        for (d, h) in device.iter().zip(&host) {
            assert!((d - h).abs() <= 1e-5, "observation {j}: Cortex-M4 {device:?}, host {host:?}");
        }
        compared += 1;
    }
    assert_eq!(compared, 8);
    let stack: usize = field("stack_forward").parse().unwrap();
    assert!(stack <= 4096, "the forward pass used {stack} bytes of stack");
    eprintln!("{}: 8 actions equal to 1e-5; forward stack {stack} B, load stack {} B", runtime.core().weight_format().name(), field("stack_load"));
}
