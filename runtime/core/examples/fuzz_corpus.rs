//! Seed corpus for the policy parser's fuzzer (`fuzz/corpus/parse_policy/`): small exported
//! policies in the `ilq-policy/1` layout, built by the core's test helpers, and near-misses of
//! them. `cargo run -p ilq-core --example fuzz_corpus` (tools/fuzz-corpus).

#[path = "../tests/common/mod.rs"]
mod common;

use std::path::Path;

fn main() -> std::io::Result<()> {
    let out = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/corpus/parse_policy");
    std::fs::create_dir_all(&out)?;
    let valid = common::policy_file(3, &[4], 2, |_, _| {});
    let seeds: [(&str, Vec<u8>); 7] = [
        ("valid-3-4-2", valid.clone()),
        ("valid-2-3-3-1", common::policy_file(2, &[3, 3], 1, |_, _| {})),
        ("bad-format", common::policy_file(3, &[4], 2, |_, m| drop(m.insert("format".into(), "x".into())))),
        ("missing-obs-std", common::policy_file(3, &[4], 2, |t, _| t.retain(|(name, ..)| name != "obs_std"))),
        ("layers-mismatch", common::policy_file(3, &[4], 2, |_, m| drop(m.insert("layers".into(), "3".into())))),
        ("truncated", valid[..valid.len() - 5].to_vec()),
        ("empty-header", [&2u64.to_le_bytes()[..], b"{}"].concat()),
    ];
    for (name, bytes) in &seeds {
        // What each seed stands for: the valid ones load, every near-miss is refused.
        let words = common::aligned(bytes);
        let loaded = ilq_core::Policy::<256>::load(common::as_bytes(&words, bytes.len()));
        assert_eq!(loaded.is_ok(), name.starts_with("valid"), "{name}: {loaded:?}");
        std::fs::write(out.join(name), bytes)?;
    }
    println!("{} seeds in {}", seeds.len(), out.display());
    Ok(())
}
