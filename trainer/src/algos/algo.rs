//! The choice among the algorithms (`ilq train --algo`) and their typed configs, read from
//! layered TOML files. Each algorithm lives in its own file with its config (`bc.rs`,
//! `td3bc.rs`, `iql.rs`, `ilq.rs`); this module only names them and parses their configs.

use serde::{Deserialize, Serialize};

use crate::algos::bc::BcConfig;
use crate::algos::ilq::IlqConfig;
use crate::algos::iql::IqlConfig;
use crate::algos::learner::RunConfig;
use crate::algos::td3bc::Td3BcConfig;

/// The algorithms `ilq train --algo` offers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Algo {
    Bc,
    Td3bc,
    Iql,
    Ilq,
}

impl Algo {
    pub const ALL: [Algo; 4] = [Algo::Bc, Algo::Td3bc, Algo::Iql, Algo::Ilq];

    pub fn name(self) -> &'static str {
        match self {
            Algo::Bc => "bc",
            Algo::Td3bc => "td3bc",
            Algo::Iql => "iql",
            Algo::Ilq => "ilq",
        }
    }

    /// What a plot or table calls it.
    pub fn label(self) -> &'static str {
        match self {
            Algo::Bc => "BC",
            Algo::Td3bc => "TD3+BC",
            Algo::Iql => "IQL",
            Algo::Ilq => "ILQ",
        }
    }
}

impl std::str::FromStr for Algo {
    type Err = String;
    fn from_str(s: &str) -> Result<Algo, String> {
        Algo::ALL.into_iter().find(|a| a.name() == s).ok_or_else(|| format!("unknown algorithm `{s}`: expected one of bc, td3bc, iql, ilq"))
    }
}

impl std::fmt::Display for Algo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// One algorithm's complete configuration.
// One value per run: the size of ILQ's variant costs nothing worth a Box.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug, PartialEq)]
pub enum AlgoConfig {
    Bc(BcConfig),
    Td3bc(Td3BcConfig),
    Iql(IqlConfig),
    Ilq(IlqConfig),
}

fn parse<T: serde::de::DeserializeOwned>(text: &str) -> Result<T, String> {
    toml::from_str(text).map_err(|e| e.to_string())
}

impl AlgoConfig {
    /// The paper defaults of `algo`.
    pub fn default_for(algo: Algo) -> AlgoConfig {
        match algo {
            Algo::Bc => AlgoConfig::Bc(BcConfig::default()),
            Algo::Td3bc => AlgoConfig::Td3bc(Td3BcConfig::default()),
            Algo::Iql => AlgoConfig::Iql(IqlConfig::default()),
            Algo::Ilq => AlgoConfig::Ilq(IlqConfig::default()),
        }
    }

    /// Parses a TOML file of `algo`'s fields (unknown keys are errors) and checks every value.
    pub fn from_toml(algo: Algo, text: &str) -> Result<AlgoConfig, String> {
        let cfg = match algo {
            Algo::Bc => AlgoConfig::Bc(parse(text)?),
            Algo::Td3bc => AlgoConfig::Td3bc(parse(text)?),
            Algo::Iql => AlgoConfig::Iql(parse(text)?),
            Algo::Ilq => AlgoConfig::Ilq(parse(text)?),
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// [`Self::from_toml`] of a file; errors name the file.
    pub fn read(algo: Algo, path: &std::path::Path) -> anyhow::Result<AlgoConfig> {
        let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        AlgoConfig::from_toml(algo, &text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
    }

    /// The config of `paths` read in order, each file's keys replacing those of the files before
    /// it (tables merge key by key): a task's config and then a variant's changes. No file: the
    /// defaults.
    pub fn read_layers(algo: Algo, paths: &[std::path::PathBuf]) -> anyhow::Result<AlgoConfig> {
        match paths {
            [] => Ok(AlgoConfig::default_for(algo)),
            [one] => AlgoConfig::read(algo, one),
            _ => {
                let mut merged = toml::Table::new();
                for p in paths {
                    let text = std::fs::read_to_string(p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
                    merge_toml(&mut merged, toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?);
                }
                let names = paths.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(" + ");
                let text = toml::to_string(&merged).map_err(|e| anyhow::anyhow!("{names}: {e}"))?;
                AlgoConfig::from_toml(algo, &text).map_err(|e| anyhow::anyhow!("{names}: {e}"))
            }
        }
    }

    pub fn to_toml(&self) -> String {
        let r = match self {
            AlgoConfig::Bc(c) => toml::to_string(c),
            AlgoConfig::Td3bc(c) => toml::to_string(c),
            AlgoConfig::Iql(c) => toml::to_string(c),
            AlgoConfig::Ilq(c) => toml::to_string(c),
        };
        r.expect("configs serialise to TOML")
    }

    pub fn algo(&self) -> Algo {
        match self {
            AlgoConfig::Bc(_) => Algo::Bc,
            AlgoConfig::Td3bc(_) => Algo::Td3bc,
            AlgoConfig::Iql(_) => Algo::Iql,
            AlgoConfig::Ilq(_) => Algo::Ilq,
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        self.run().validate()?;
        match self {
            AlgoConfig::Bc(c) => c.validate(),
            AlgoConfig::Td3bc(c) => c.validate(),
            AlgoConfig::Iql(c) => c.validate(),
            AlgoConfig::Ilq(c) => c.validate(),
        }
    }

    pub fn run(&self) -> &RunConfig {
        match self {
            AlgoConfig::Bc(c) => &c.run,
            AlgoConfig::Td3bc(c) => &c.run,
            AlgoConfig::Iql(c) => &c.run,
            AlgoConfig::Ilq(c) => &c.run,
        }
    }

    pub fn run_mut(&mut self) -> &mut RunConfig {
        match self {
            AlgoConfig::Bc(c) => &mut c.run,
            AlgoConfig::Td3bc(c) => &mut c.run,
            AlgoConfig::Iql(c) => &mut c.run,
            AlgoConfig::Ilq(c) => &mut c.run,
        }
    }

    pub fn batch_size(&self) -> usize {
        match self {
            AlgoConfig::Bc(c) => c.batch_size,
            AlgoConfig::Td3bc(c) => c.batch_size,
            AlgoConfig::Iql(c) => c.batch_size,
            AlgoConfig::Ilq(c) => c.batch_size,
        }
    }

    /// Whether states are normalised by the dataset's mean and std (+1e-3), as TD3+BC does; the
    /// exported policy then carries the statistics.
    pub fn normalize_states(&self) -> bool {
        match self {
            AlgoConfig::Bc(c) => c.normalize_states,
            AlgoConfig::Td3bc(c) => c.normalize_states,
            AlgoConfig::Iql(_) | AlgoConfig::Ilq(_) => false,
        }
    }

    /// Whether rewards are scaled by 1000 / (max - min episode return), IQL's locomotion rule.
    pub fn scale_rewards(&self) -> bool {
        matches!(self, AlgoConfig::Iql(c) if c.scale_rewards)
    }

    /// The same configuration with another step budget (what a resumed run may change).
    pub fn with_steps(&self, steps: usize) -> AlgoConfig {
        let mut c = self.clone();
        c.run_mut().steps = steps;
        c
    }
}

/// `from`'s keys into `into`, replacing values and merging tables key by key.
fn merge_toml(into: &mut toml::Table, from: toml::Table) {
    for (k, v) in from {
        match (into.get_mut(&k), v) {
            (Some(toml::Value::Table(a)), toml::Value::Table(b)) => merge_toml(a, b),
            (_, v) => {
                into.insert(k, v);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layered_configs_replace_keys_and_merge_tables() {
        let guard = tempfile::Builder::new().prefix("ilq-layers-").tempdir().unwrap();
        let dir = guard.path().to_path_buf();
        std::fs::create_dir_all(&dir).unwrap();
        let (a, b) = (dir.join("task.toml"), dir.join("row.toml"));
        std::fs::write(&a, "eta = 0.9\ndelta = 1.0\n[run]\neval_every = 5\n").unwrap();
        std::fs::write(&b, "eta = 0.5\n[run]\neval_episodes = 3\n").unwrap();
        let AlgoConfig::Ilq(c) = AlgoConfig::read_layers(Algo::Ilq, &[a, b]).unwrap() else { panic!("an ilq config") };
        assert_eq!((c.eta, c.delta, c.run.eval_every, c.run.eval_episodes), (0.5, 1.0, 5, 3));
    }

    #[test]
    fn every_algorithm_parses_its_defaults_back() {
        for algo in Algo::ALL {
            let c = AlgoConfig::default_for(algo);
            assert_eq!(AlgoConfig::from_toml(algo, &c.to_toml()).unwrap(), c, "{algo}");
            assert_eq!(algo.name().parse::<Algo>().unwrap(), algo);
        }
        assert!("cql".parse::<Algo>().unwrap_err().contains("expected one of bc, td3bc, iql, ilq"));
    }

    #[test]
    fn the_run_table_is_checked_for_every_algorithm() {
        for algo in Algo::ALL {
            let e = AlgoConfig::from_toml(algo, "[run]\neval_every = 0").unwrap_err();
            assert!(e.contains("run.eval_every = 0"), "{algo}: {e}");
            let e = AlgoConfig::from_toml(algo, "[run]\nstepz = 10").unwrap_err();
            assert!(e.contains("unknown field `stepz`"), "{algo}: {e}");
            let c = AlgoConfig::from_toml(algo, "[run]\nsteps = 10").unwrap();
            assert_eq!((c.run().steps, c.run().eval_every), (10, 5000));
        }
    }
}
