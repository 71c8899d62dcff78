//! Per-stage wall-clock milliseconds: every stage reports its time, and `eval`, the worker and the
//! API all read them from here.

use std::time::Instant;

/// Milliseconds spent per named stage, in the order the stages ran. A stage timed twice adds up.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct StageTimings {
    pub stages: Vec<(String, f64)>,
}

impl StageTimings {
    /// Runs `f`, adding its wall time to `stage`.
    pub fn time<T>(&mut self, stage: &str, f: impl FnOnce() -> T) -> T {
        let start = Instant::now();
        let out = f();
        self.add(stage, start.elapsed().as_secs_f64() * 1e3);
        out
    }

    pub fn add(&mut self, stage: &str, ms: f64) {
        match self.stages.iter_mut().find(|(name, _)| name == stage) {
            Some((_, total)) => *total += ms,
            None => self.stages.push((stage.to_string(), ms)),
        }
    }

    /// Adds every stage of `other`.
    pub fn merge(&mut self, other: &StageTimings) {
        for (stage, ms) in &other.stages {
            self.add(stage, *ms);
        }
    }

    pub fn get(&self, stage: &str) -> Option<f64> {
        self.stages
            .iter()
            .find(|(name, _)| name == stage)
            .map(|(_, ms)| *ms)
    }

    pub fn total_ms(&self) -> f64 {
        self.stages.iter().map(|(_, ms)| ms).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn repeated_stages_add_up_in_first_seen_order() {
        let mut t = StageTimings::default();
        t.add("features", 2.0);
        t.add("ransac", 1.0);
        t.add("features", 3.0);
        assert_eq!(
            t.stages,
            vec![("features".into(), 5.0), ("ransac".into(), 1.0)]
        );
        assert_eq!(t.total_ms(), 6.0);
    }
}
