//! D4RL normalized score: `100 * (R - ref_min) / (ref_max - ref_min)`, with D4RL's reference returns
//! (ref_min: a random policy's mean return over 100 episodes, ref_max: an expert's).

use crate::error::SimError;

/// The reference returns of one D4RL task.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RefReturns {
    pub min: f64,
    pub max: f64,
}

impl RefReturns {
    pub fn normalize(&self, episode_return: f64) -> f64 {
        100.0 * (episode_return - self.min) / (self.max - self.min)
    }
}

const fn refs(min: f64, max: f64) -> RefReturns {
    RefReturns { min, max }
}

/// Reference returns of `task`: a D4RL task name (`hopper-medium-v2`, `maze2d-umaze-dense-v1`,
/// `pen-human-v1`); locomotion also accepts the bare env name (`hopper`) and a name without the
/// version (`hopper-medium`), Maze2D its name without the version (`maze2d-umaze-dense`).
pub fn ref_returns(task: &str) -> Result<RefReturns, SimError> {
    let unknown = || SimError::UnknownTask(task.to_string());
    let mut words: Vec<&str> = task.split('-').collect();
    let locomotion = match words[0] {
        "hopper" => Some(refs(-20.272305, 3234.3)),
        "halfcheetah" => Some(refs(-280.178953, 12135.0)),
        "walker2d" => Some(refs(1.629008, 4592.3)),
        _ => None,
    };
    if let Some(r) = locomotion {
        if words.len() > 1 && words.last() == Some(&"v2") {
            words.pop();
        }
        let level_ok = words[1..].iter().all(|w| !w.is_empty() && w.bytes().all(|b| b.is_ascii_lowercase()));
        return if level_ok { Ok(r) } else { Err(unknown()) };
    }
    // Maze2D, like locomotion, also goes by its name without the version.
    let versioned = if task.starts_with("maze2d-") && !task.ends_with("-v1") { format!("{task}-v1") } else { task.to_string() };
    match versioned.as_str() {
        "maze2d-umaze-v1" => Ok(refs(23.85, 161.86)),
        "maze2d-umaze-dense-v1" => Ok(refs(68.537689, 193.66285642381482)),
        "maze2d-medium-v1" => Ok(refs(13.13, 277.39)),
        "maze2d-medium-dense-v1" => Ok(refs(44.264742, 297.4552547777125)),
        "maze2d-large-v1" => Ok(refs(6.7, 273.99)),
        "maze2d-large-dense-v1" => Ok(refs(30.569041, 303.4857382709002)),
        "pen-human-v0" | "pen-human-v1" | "pen-cloned-v0" | "pen-cloned-v1" => Ok(refs(96.262799, 3076.8331017826877)),
        _ => Err(unknown()),
    }
}

/// D4RL normalized score of an undiscounted episode return on `task`.
pub fn normalized_score(task: &str, episode_return: f64) -> Result<f64, SimError> {
    Ok(ref_returns(task)?.normalize(episode_return))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every task's constants against D4RL's literal values (its REF_MIN_SCORE and REF_MAX_SCORE,
    /// as the project's notes on D4RL list them), and the score is 0 and 100 there.
    #[test]
    fn reference_returns_are_d4rls_literal_values() {
        for (task, min, max) in [
            ("hopper-medium-v2", -20.272305, 3234.3),
            ("hopper-random", -20.272305, 3234.3),
            ("halfcheetah-medium-replay-v2", -280.178953, 12135.0),
            ("walker2d-expert-v2", 1.629008, 4592.3),
            ("maze2d-umaze-v1", 23.85, 161.86),
            ("maze2d-umaze-dense-v1", 68.537689, 193.66285642381482),
            ("maze2d-medium-v1", 13.13, 277.39),
            ("maze2d-medium-dense-v1", 44.264742, 297.4552547777125),
            ("maze2d-large-v1", 6.7, 273.99),
            ("maze2d-large-dense-v1", 30.569041, 303.4857382709002),
            ("pen-human-v1", 96.262799, 3076.8331017826877),
            ("pen-cloned-v0", 96.262799, 3076.8331017826877),
        ] {
            let r = ref_returns(task).unwrap();
            assert_eq!((r.min, r.max), (min, max), "{task}");
            assert_eq!(normalized_score(task, min).unwrap(), 0.0, "{task}");
            assert!((normalized_score(task, max).unwrap() - 100.0).abs() < 1e-9, "{task}");
        }
    }

    #[test]
    fn hand_computed_scores() {
        // 100 * (1000 + 20.272305) / (3234.3 + 20.272305)
        assert!((normalized_score("hopper-medium-v2", 1000.0).unwrap() - 31.348890).abs() < 1e-6);
        // 100 * (4800 + 280.178953) / (12135 + 280.178953)
        assert!((normalized_score("halfcheetah", 4800.0).unwrap() - 40.919096).abs() < 1e-6);
        // 100 * (0 - 1.629008) / (4592.3 - 1.629008)
        assert!((normalized_score("walker2d-random", 0.0).unwrap() + 0.0354852).abs() < 1e-7);
        // sparse and dense maze2d differ
        assert!((normalized_score("maze2d-medium-v1", 100.0).unwrap() - 32.872928).abs() < 1e-6);
        assert!((normalized_score("maze2d-medium-dense-v1", 100.0).unwrap() - 22.013170).abs() < 1e-6);
    }

    #[test]
    fn unknown_tasks_are_refused_with_the_name() {
        for task in ["ant-medium-v2", "hopper-medium-v0", "maze2d-umaze-v0", "pen-expert-v1", "", "hopper--v2"] {
            let err = ref_returns(task).unwrap_err().to_string();
            assert!(err.contains(&format!("`{task}`")), "{err}");
        }
    }
}
