//! Change detection's data (paper Sec. III-E, "Dynamic Detection and Refinement"): the consistency scores of
//! an instance in one revisit frame, the evidence an instance gathers over frames, and the log of every
//! change applied to the map (`changes.json`).

use bevy_ecs::component::Component;
use bevy_ecs::resource::Resource;
use std::collections::VecDeque;

/// The joint consistency of one instance in one frame: S_change = λ10·S_geo + λ11·S_app + λ12·S_sem.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ConsistencyScores {
    /// Share of the instance's visible, valid-depth pixels whose rendered depth is within τd of the observed.
    pub geo: f32,
    /// SSIM of the rendered and the observed colour inside the instance's rendered mask.
    pub app: f32,
    /// Cosine of the image features of the rendered and the observed crops; `None` without an image encoder
    /// (the weights of the other two terms then share its weight).
    pub sem: Option<f32>,
    pub total: f32,
    /// Pixels of the rendered mask the scores were taken over.
    pub pixels: u32,
}

/// One frame's check of one instance.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ConsistencyCheck {
    pub session: u32,
    pub frame: usize,
    pub scores: ConsistencyScores,
    pub inconsistent: bool,
}

/// The last `change.evidence_frames` checks of an instance, taken in frames that saw it unoccluded.
#[derive(Component, Clone, Debug, Default)]
pub struct ChangeEvidence {
    pub checks: VecDeque<ConsistencyCheck>,
}

impl ChangeEvidence {
    /// Adds a check, keeping the last `window`.
    pub fn push(&mut self, check: ConsistencyCheck, window: usize) {
        self.checks.push_back(check);
        while self.checks.len() > window.max(1) {
            self.checks.pop_front();
        }
    }

    pub fn inconsistent(&self) -> usize {
        self.checks.iter().filter(|c| c.inconsistent).count()
    }
}

/// What a change did to the map.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ChangeKind {
    Removed,
    Added,
    Moved,
}

/// One change applied to the map.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ChangeRecord {
    pub session: u32,
    pub frame: usize,
    pub instance: u32,
    pub kind: ChangeKind,
    /// The instance's perceived category, when its detections named one.
    pub category: Option<String>,
    /// Centre of the instance's Gaussians before (removed, moved) and after (added, moved) the change, world.
    pub from: Option<[f32; 3]>,
    pub to: Option<[f32; 3]>,
    /// Size of the instance's box (its graph node's box; for an instance without one, its Gaussians' means
    /// between the 5 % and 95 % quantiles per axis) when the change was applied, metres: what a move's size
    /// check compared.
    #[serde(default)]
    pub size: Option<[f32; 3]>,
    /// The checks that decided it (a removal's last `change.evidence_frames`).
    pub checks: Vec<ConsistencyCheck>,
    /// Why, in a few words (a removal that took its supporter with it says so).
    pub reason: String,
}

/// Every change applied so far, in order, and every check made (for changes.json, the viewer and the
/// benchmarks).
#[derive(Resource, Default, Debug)]
pub struct ChangeLog {
    pub records: Vec<ChangeRecord>,
    /// (instance id, check), in the order made.
    pub checks: Vec<(u32, ConsistencyCheck)>,
    /// Every (session, frame, instance) in which an instance in view was hidden (behind the map or behind
    /// something new) and got no verdict.
    pub occluded: Vec<(u32, usize, u32)>,
}

impl ChangeLog {
    /// The checks made in one frame: the last ones of the history.
    pub fn frame_checks(&self, session: u32, frame: usize) -> impl Iterator<Item = &(u32, ConsistencyCheck)> {
        let start =
            self.checks.iter().rposition(|(_, c)| (c.session, c.frame) != (session, frame)).map_or(0, |i| i + 1);
        self.checks[start..].iter()
    }
}
