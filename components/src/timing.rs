//! Wall time of each stage in each frame, and the summary printed at the end of a run.

use bevy_ecs::resource::Resource;
use serde::Serialize;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use crate::stage::Stage;

/// Per-stage wall times. `enter`/`exit` are called by the engine's edge systems. A run of the schedule that
/// found the feed ended (no frame ingested) is not a frame: what its stages took (a revisit's Refine, the
/// session's final graph) is kept apart, per session end, by `finish_session_end`.
#[derive(Resource, Default, Debug)]
pub struct StageTimings {
    open: BTreeMap<&'static str, Instant>,
    current: Vec<(&'static str, Duration)>,
    frame_started: Option<Instant>,
    /// One entry per completed frame: stage name → seconds.
    pub frames: Vec<Vec<(&'static str, f64)>>,
    /// Wall time of each completed frame, in seconds.
    pub frame_seconds: Vec<f64>,
    /// One entry per feed end: stage name → seconds of the stages that ran when it ended.
    pub session_ends: Vec<Vec<(&'static str, f64)>>,
}

impl StageTimings {
    pub fn enter(&mut self, stage: Stage) {
        let now = Instant::now();
        self.frame_started.get_or_insert(now);
        self.open.insert(stage.name(), now);
    }

    pub fn exit(&mut self, stage: Stage) {
        if let Some(start) = self.open.remove(stage.name()) {
            self.current.push((stage.name(), start.elapsed()));
        }
    }

    /// Closes the frame: its stage times join the record.
    pub fn finish_frame(&mut self) {
        let total = self.frame_started.take().map(|t| t.elapsed().as_secs_f64()).unwrap_or(0.0);
        let frame = self.current.drain(..).map(|(name, d)| (name, d.as_secs_f64())).collect();
        self.frames.push(frame);
        self.frame_seconds.push(total);
        self.open.clear();
    }

    /// Closes a run of the schedule that found the feed exhausted: the times of the stages that run at a
    /// session's end (`ran`; the others' edges only measured their own skip) are kept as a session end's,
    /// not a frame's.
    pub fn finish_session_end(&mut self, ran: &[Stage]) {
        let stages: Vec<_> = self
            .current
            .drain(..)
            .filter(|(name, _)| ran.iter().any(|s| s.name() == *name))
            .map(|(name, d)| (name, d.as_secs_f64()))
            .collect();
        if !stages.is_empty() {
            self.session_ends.push(stages);
        }
        self.open.clear();
        self.frame_started = None;
    }

    pub fn summary(&self) -> TimingSummary {
        let mut order: Vec<&'static str> = Vec::new();
        let mut by_stage: BTreeMap<&'static str, Vec<f64>> = BTreeMap::new();
        for frame in &self.frames {
            for (name, secs) in frame {
                if !by_stage.contains_key(name) {
                    order.push(name);
                }
                by_stage.entry(name).or_default().push(*secs);
            }
        }
        let stages = order
            .into_iter()
            .map(|name| {
                let samples = &by_stage[name];
                StageSummary::from_samples(name, samples)
            })
            .collect();
        let total: f64 = self.frame_seconds.iter().sum();
        let frames = self.frame_seconds.len();
        let mut end_order: Vec<&'static str> = Vec::new();
        let mut at_end: BTreeMap<&'static str, Vec<f64>> = BTreeMap::new();
        for end in &self.session_ends {
            for (name, secs) in end {
                if !at_end.contains_key(name) {
                    end_order.push(name);
                }
                at_end.entry(name).or_default().push(*secs);
            }
        }
        TimingSummary {
            frames,
            total_seconds: total,
            fps: if total > 0.0 { frames as f64 / total } else { 0.0 },
            frame: StageSummary::from_samples("frame", &self.frame_seconds),
            stages,
            session_end: end_order.into_iter().map(|name| StageSummary::from_samples(name, &at_end[name])).collect(),
        }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct StageSummary {
    pub stage: String,
    pub mean_ms: f64,
    pub p50_ms: f64,
    pub p95_ms: f64,
    pub total_s: f64,
}

impl StageSummary {
    fn from_samples(name: &str, samples: &[f64]) -> Self {
        let mut sorted = samples.to_vec();
        sorted.sort_by(f64::total_cmp);
        let total: f64 = sorted.iter().sum();
        let mean = if sorted.is_empty() { 0.0 } else { total / sorted.len() as f64 };
        Self {
            stage: name.to_string(),
            mean_ms: mean * 1e3,
            p50_ms: percentile(&sorted, 0.50) * 1e3,
            p95_ms: percentile(&sorted, 0.95) * 1e3,
            total_s: total,
        }
    }
}

/// Nearest-rank percentile of sorted samples (0 for none): with few frames, interpolating would invent
/// times no frame took.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let rank = (q * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

#[derive(Clone, Debug, Serialize)]
pub struct TimingSummary {
    pub frames: usize,
    pub total_seconds: f64,
    pub fps: f64,
    pub frame: StageSummary,
    pub stages: Vec<StageSummary>,
    /// The stages run when a session's feed ended (one sample per session end).
    pub session_end: Vec<StageSummary>,
}

impl TimingSummary {
    /// A fixed-width table for the terminal.
    pub fn table(&self) -> String {
        let mut out =
            format!("{:<16} {:>10} {:>10} {:>10} {:>10}\n", "stage", "mean ms", "p50 ms", "p95 ms", "total s");
        for s in self.stages.iter().chain(std::iter::once(&self.frame)) {
            out.push_str(&format!(
                "{:<16} {:>10.3} {:>10.3} {:>10.3} {:>10.3}\n",
                s.stage, s.mean_ms, s.p50_ms, s.p95_ms, s.total_s
            ));
        }
        out.push_str(&format!("{} frames in {:.3} s: {:.2} frames/s\n", self.frames, self.total_seconds, self.fps));
        for s in &self.session_end {
            out.push_str(&format!(
                "{:<16} {:>10.3} ms at each session end, {:.3} s in all\n",
                s.stage, s.mean_ms, s.total_s
            ));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_use_nearest_rank() {
        let sorted: Vec<f64> = (1..=20).map(f64::from).collect();
        assert_eq!(percentile(&sorted, 0.5), 10.0);
        assert_eq!(percentile(&sorted, 0.95), 19.0);
        assert_eq!(percentile(&[3.0], 0.95), 3.0);
    }

    #[test]
    fn a_session_end_keeps_only_the_stages_that_run_there_and_is_not_a_frame() {
        let mut t = StageTimings::default();
        t.enter(Stage::Integrate);
        t.exit(Stage::Integrate);
        t.finish_frame();
        t.enter(Stage::Integrate);
        t.exit(Stage::Integrate);
        t.enter(Stage::Refine);
        std::thread::sleep(Duration::from_millis(2));
        t.exit(Stage::Refine);
        t.finish_session_end(&[Stage::Refine]);
        let s = t.summary();
        assert_eq!(s.frames, 1);
        assert_eq!(s.session_end.len(), 1);
        assert_eq!(s.session_end[0].stage, "refine");
        assert!(s.session_end[0].total_s >= 0.002);
        assert!(s.stages.iter().all(|x| x.stage != "refine"));
    }
}
