//! The stages of the frame loop as system sets, and the order each session mode runs them in.

use bevy_ecs::schedule::{ScheduleLabel, SystemSet};

/// One stage of the frame loop. Systems join a stage with `.in_set(Stage::X)`; the order of stages is
/// fixed per session mode by chaining these sets, never by the order systems were added in.
#[derive(SystemSet, Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Stage {
    Ingest,
    Perceive,
    Relocalize,
    DetectChange,
    Integrate,
    Associate,
    Densify,
    Optimize,
    Refine,
    Graph,
    Reason,
    Log,
    /// A stage a plug-in adds; placed with `Engine::add_stage_after` / `add_stage_before`.
    Custom(&'static str),
}

impl Stage {
    pub fn name(&self) -> &'static str {
        match self {
            Stage::Ingest => "ingest",
            Stage::Perceive => "perceive",
            Stage::Relocalize => "relocalize",
            Stage::DetectChange => "detect_change",
            Stage::Integrate => "integrate",
            Stage::Associate => "associate",
            Stage::Densify => "densify",
            Stage::Optimize => "optimize",
            Stage::Refine => "refine",
            Stage::Graph => "graph",
            Stage::Reason => "reason",
            Stage::Log => "log",
            Stage::Custom(name) => name,
        }
    }
}

/// The instants just before and just after a stage's systems. The engine puts a timing system in each, so
/// that per-stage wall time is measured by the schedule itself and holds under the multi-threaded executor.
#[derive(SystemSet, Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum StageEdge {
    Enter(Stage),
    Exit(Stage),
}

/// What kind of session a sequence of frames belongs to; each has its own schedule.
#[derive(ScheduleLabel, Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SessionMode {
    /// First visit: build the map.
    Mapping,
    /// Later visit: relocalize, detect and apply changes.
    Revisit,
}

impl SessionMode {
    pub const ALL: [SessionMode; 2] = [SessionMode::Mapping, SessionMode::Revisit];

    /// The design's order of stages for this mode.
    pub fn default_order(self) -> Vec<Stage> {
        use Stage::*;
        match self {
            SessionMode::Mapping => {
                vec![Ingest, Perceive, Integrate, Associate, Densify, Optimize, Graph, Reason, Log]
            }
            // A revisit removes what changed before it integrates what is new, so DetectChange comes
            // before Integrate, and Densify only sees the residual detections.
            SessionMode::Revisit => vec![
                Ingest,
                Perceive,
                Relocalize,
                DetectChange,
                Integrate,
                Associate,
                Densify,
                Refine,
                Graph,
                Reason,
                Log,
            ],
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            SessionMode::Mapping => "mapping",
            SessionMode::Revisit => "revisit",
        }
    }
}
