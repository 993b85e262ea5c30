//! Any text as any algorithm's config: a typed error that names a field or the TOML's fault, or
//! a config that passes its own checks and survives writing and reading back (what a run's
//! config.toml goes through), never a panic.
#![no_main]

use ilq_trainer::algos::algo::{Algo, AlgoConfig};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&pick, rest)) = data.split_first() else { return };
    let Ok(text) = std::str::from_utf8(rest) else { return };
    let algo = Algo::ALL[pick as usize % Algo::ALL.len()];
    match AlgoConfig::from_toml(algo, text) {
        Ok(cfg) => {
            let again = AlgoConfig::from_toml(algo, &cfg.to_toml()).unwrap_or_else(|e| panic!("{algo:?}: written config refused: {e}"));
            assert_eq!(again.to_toml(), cfg.to_toml(), "{algo:?}");
        }
        Err(e) => assert!(!e.trim().is_empty()),
    }
});
