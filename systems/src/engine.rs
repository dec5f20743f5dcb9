//! The engine: one bevy_ecs World, one schedule per session mode built from the same stage sets, and the
//! plug-in surface that the default pipeline (`crate::plugins`) and experiments use to add or replace
//! systems, resources and stages.

use bevy_ecs::message::message_update_system;
use bevy_ecs::prelude::*;
use bevy_ecs::schedule::{MultiThreadedExecutor, ScheduleConfigs};
use bevy_ecs::system::ScheduleSystem;
use dgsg_components::backend::{RenderFailures, SplatRenderer};
use dgsg_components::frame::FeedStatus;
use dgsg_components::scene::SplatScene;
use dgsg_components::timing::StageTimings;
use dgsg_components::{Config, CurrentFrame, FrameFeed, SessionMode, Stage, StageEdge};
use std::collections::HashMap;

/// The set of a stage's default system registered under a name, so that other systems can be ordered
/// after it (`.after(DefaultSystem::named("perceive"))`) and stay ordered after a replacement.
#[derive(SystemSet, Clone, Debug, PartialEq, Eq, Hash)]
pub struct DefaultSystem(pub String);

impl DefaultSystem {
    pub fn named(name: &str) -> Self {
        Self(name.to_string())
    }
}

/// A unit of engine setup: systems, resources, stages. Experiments are plug-ins.
pub trait Plugin {
    fn name(&self) -> String {
        std::any::type_name::<Self>().to_string()
    }
    fn build(&self, engine: &mut Engine);
}

#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error("no default system named `{0}` (known: {1})")]
    UnknownSystem(String, String),
    #[error("stage `{stage}` is not in the {mode} schedule (its stages: {order})")]
    UnknownStage { stage: String, mode: &'static str, order: String },
    #[error("stage `{0}` already exists")]
    DuplicateStage(String),
    #[error("systems were added to stage `{0}`, which no session mode runs; place it with add_stage_after")]
    OrphanStage(String),
    #[error("{0}")]
    Source(String),
}

/// The stages that change the map from a frame's content: held-out frames skip them.
const MAPPING_STAGES: [Stage; 4] = [Stage::Integrate, Stage::Associate, Stage::Densify, Stage::Optimize];
/// The stages a revisit's held-out frames skip: they are for evaluation only (the map is rendered at their
/// recorded poses before and after the revisit's update).
const REVISIT_STAGES: [Stage; 6] =
    [Stage::Relocalize, Stage::DetectChange, Stage::Integrate, Stage::Associate, Stage::Densify, Stage::Refine];

/// Stages that also run once when a session's feed ends: a revisit's localized refinement, then the
/// session's final graph and its logging.
pub const SESSION_END_STAGES: [Stage; 3] = [Stage::Refine, Stage::Graph, Stage::Log];

type SystemFactory = Box<dyn Fn() -> ScheduleConfigs<ScheduleSystem> + Send + Sync>;

/// Which modes a registered system runs in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Modes {
    /// Every mode whose order holds the stage.
    All,
    Only(SessionMode),
}

struct SystemEntry {
    /// Named entries are the stages' default systems; a plug-in can replace them by name.
    name: Option<String>,
    stage: Stage,
    modes: Modes,
    factory: SystemFactory,
}

/// The engine. `world` is public so that tools and tests can inspect entities and resources directly.
pub struct Engine {
    pub world: World,
    orders: HashMap<SessionMode, Vec<Stage>>,
    entries: Vec<SystemEntry>,
    schedules: HashMap<SessionMode, Schedule>,
    mode: SessionMode,
    plugins: Vec<String>,
    replaced: std::collections::HashSet<String>,
}

fn boxed<M>(systems: impl IntoScheduleConfigs<ScheduleSystem, M> + Clone + Send + Sync + 'static) -> SystemFactory {
    Box::new(move || systems.clone().into_configs())
}

impl Engine {
    /// The engine with the default pipeline ([`crate::plugins::DefaultPlugins`]: mapping, evaluation, scene
    /// graph), in mapping mode: what `dgsg run` replays with.
    pub fn new(config: Config) -> Self {
        let mut engine = Self::bare(config);
        engine.add_plugin(crate::plugins::DefaultPlugins);
        engine
    }

    /// The engine's core alone: the frame feed (Ingest), perception (Perceive), stage timings, the Gaussian
    /// scene and its renderer (the CPU reference). Plug-ins add everything else.
    pub fn bare(config: Config) -> Self {
        let mut world = World::new();
        world.insert_resource(config);
        world.init_resource::<CurrentFrame>();
        world.init_resource::<FeedStatus>();
        world.init_resource::<StageTimings>();
        world.init_resource::<SplatScene>();
        world.init_resource::<RenderFailures>();
        world.insert_resource(SplatRenderer(Box::new(crate::splat::CpuSplat)));
        let orders = SessionMode::ALL.iter().map(|&m| (m, m.default_order())).collect();
        let mut engine = Self {
            world,
            orders,
            entries: Vec::new(),
            schedules: HashMap::new(),
            mode: SessionMode::Mapping,
            plugins: Vec::new(),
            replaced: Default::default(),
        };
        engine.add_default_system("ingest", Stage::Ingest, crate::ingest::ingest_frame);
        engine.add_default_system("perceive", Stage::Perceive, crate::perceive::perceive_frame);
        engine
    }

    pub fn config(&self) -> &Config {
        self.world.resource::<Config>()
    }

    /// Inserts `resource` unless the world has one (a plug-in's default that an earlier plug-in or the
    /// shell may have set).
    pub fn init_resource<R: Resource + FromWorld>(&mut self) -> &mut Self {
        self.world.init_resource::<R>();
        self
    }

    /// Replaces the renderer every stage renders with.
    pub fn set_renderer(&mut self, backend: impl dgsg_components::splat::SplatBackend + 'static) -> &mut Self {
        self.world.insert_resource(SplatRenderer(Box::new(backend)));
        crate::scene::prepare_renderer(&mut self.world);
        self
    }

    pub fn add_plugin(&mut self, plugin: impl Plugin) -> &mut Self {
        self.plugins.push(plugin.name());
        plugin.build(self);
        self
    }

    /// Names of the plug-ins added, in order.
    pub fn plugins(&self) -> &[String] {
        &self.plugins
    }

    /// Adds systems to `stage` in every session mode that runs it.
    pub fn add_systems<M>(
        &mut self,
        stage: Stage,
        systems: impl IntoScheduleConfigs<ScheduleSystem, M> + Clone + Send + Sync + 'static,
    ) -> &mut Self {
        self.entries.push(SystemEntry { name: None, stage, modes: Modes::All, factory: boxed(systems) });
        self.schedules.clear();
        self
    }

    /// Adds systems built by `factory` to `stage` of one session mode only.
    pub fn add_systems_to_with<M, C>(
        &mut self,
        mode: SessionMode,
        stage: Stage,
        factory: impl Fn() -> C + Send + Sync + 'static,
    ) -> &mut Self
    where
        C: IntoScheduleConfigs<ScheduleSystem, M>,
    {
        let factory: SystemFactory = Box::new(move || factory().into_configs());
        self.entries.push(SystemEntry { name: None, stage, modes: Modes::Only(mode), factory });
        self.schedules.clear();
        self
    }

    /// Adds systems built by `factory`, for configurations that are not `Clone` (`.chain()`, `.after(..)`):
    /// each mode's schedule calls it once.
    pub fn add_systems_with<M, C>(&mut self, stage: Stage, factory: impl Fn() -> C + Send + Sync + 'static) -> &mut Self
    where
        C: IntoScheduleConfigs<ScheduleSystem, M>,
    {
        let factory: SystemFactory = Box::new(move || factory().into_configs());
        self.entries.push(SystemEntry { name: None, stage, modes: Modes::All, factory });
        self.schedules.clear();
        self
    }

    /// Adds systems to `stage` of one session mode only.
    pub fn add_systems_to<M>(
        &mut self,
        mode: SessionMode,
        stage: Stage,
        systems: impl IntoScheduleConfigs<ScheduleSystem, M> + Clone + Send + Sync + 'static,
    ) -> &mut Self {
        self.entries.push(SystemEntry { name: None, stage, modes: Modes::Only(mode), factory: boxed(systems) });
        self.schedules.clear();
        self
    }

    /// Registers the default system of a stage under a name that plug-ins can replace.
    pub fn add_default_system<M>(
        &mut self,
        name: &str,
        stage: Stage,
        systems: impl IntoScheduleConfigs<ScheduleSystem, M> + Clone + Send + Sync + 'static,
    ) -> &mut Self {
        self.entries.retain(|e| e.name.as_deref() != Some(name));
        self.entries.push(SystemEntry {
            name: Some(name.to_string()),
            stage,
            modes: Modes::All,
            factory: boxed(systems),
        });
        self.schedules.clear();
        self
    }

    /// `add_default_system` for configurations that are not `Clone` (`.chain()`, `.after(..)`).
    pub fn add_default_system_with<M, C>(
        &mut self,
        name: &str,
        stage: Stage,
        factory: impl Fn() -> C + Send + Sync + 'static,
    ) -> &mut Self
    where
        C: IntoScheduleConfigs<ScheduleSystem, M>,
    {
        self.entries.retain(|e| e.name.as_deref() != Some(name));
        let factory: SystemFactory = Box::new(move || factory().into_configs());
        self.entries.push(SystemEntry { name: Some(name.to_string()), stage, modes: Modes::All, factory });
        self.schedules.clear();
        self
    }

    /// Replaces the default system registered as `name`; it keeps its stage.
    pub fn replace_system<M>(
        &mut self,
        name: &str,
        systems: impl IntoScheduleConfigs<ScheduleSystem, M> + Clone + Send + Sync + 'static,
    ) -> Result<&mut Self, EngineError> {
        let known = self.default_system_names().join(", ");
        let entry = self
            .entries
            .iter_mut()
            .find(|e| e.name.as_deref() == Some(name))
            .ok_or_else(|| EngineError::UnknownSystem(name.to_string(), known))?;
        entry.factory = boxed(systems);
        self.replaced.insert(name.to_string());
        self.schedules.clear();
        Ok(self)
    }

    /// Removes the default system registered as `name`, leaving its stage to other systems.
    pub fn remove_default_system(&mut self, name: &str) -> Result<&mut Self, EngineError> {
        let known = self.default_system_names().join(", ");
        let before = self.entries.len();
        self.entries.retain(|e| e.name.as_deref() != Some(name));
        if self.entries.len() == before {
            return Err(EngineError::UnknownSystem(name.to_string(), known));
        }
        self.replaced.insert(name.to_string());
        self.schedules.clear();
        Ok(self)
    }

    /// Whether the default system `name` was replaced or removed by a plug-in.
    pub fn is_replaced(&self, name: &str) -> bool {
        self.replaced.contains(name)
    }

    pub fn default_system_names(&self) -> Vec<String> {
        self.entries.iter().filter_map(|e| e.name.clone()).collect()
    }

    pub fn insert_resource<R: Resource>(&mut self, resource: R) -> &mut Self {
        self.world.insert_resource(resource);
        self
    }

    /// Inserts a new stage right after `anchor` in every mode that has `anchor` (or only `mode`).
    pub fn add_stage_after(
        &mut self,
        mode: Option<SessionMode>,
        stage: Stage,
        anchor: Stage,
    ) -> Result<&mut Self, EngineError> {
        self.insert_stage(mode, stage, anchor, 1)
    }

    /// Inserts a new stage right before `anchor` in every mode that has `anchor` (or only `mode`).
    pub fn add_stage_before(
        &mut self,
        mode: Option<SessionMode>,
        stage: Stage,
        anchor: Stage,
    ) -> Result<&mut Self, EngineError> {
        self.insert_stage(mode, stage, anchor, 0)
    }

    fn insert_stage(
        &mut self,
        mode: Option<SessionMode>,
        stage: Stage,
        anchor: Stage,
        offset: usize,
    ) -> Result<&mut Self, EngineError> {
        let modes: Vec<SessionMode> = match mode {
            Some(m) => vec![m],
            None => SessionMode::ALL.iter().copied().filter(|m| self.orders[m].contains(&anchor)).collect(),
        };
        if modes.is_empty() {
            return Err(EngineError::UnknownStage { stage: anchor.name().into(), mode: "any", order: String::new() });
        }
        for m in &modes {
            let order = &self.orders[m];
            if order.contains(&stage) {
                return Err(EngineError::DuplicateStage(stage.name().into()));
            }
            if !order.contains(&anchor) {
                return Err(EngineError::UnknownStage {
                    stage: anchor.name().into(),
                    mode: m.name(),
                    order: order_names(order),
                });
            }
        }
        for m in modes {
            let order = self.orders.get_mut(&m).expect("every mode has an order");
            let at = order.iter().position(|s| *s == anchor).expect("checked above") + offset;
            order.insert(at, stage);
        }
        self.schedules.clear();
        Ok(self)
    }

    pub fn stage_order(&self, mode: SessionMode) -> &[Stage] {
        &self.orders[&mode]
    }

    pub fn mode(&self) -> SessionMode {
        self.mode
    }

    /// Switches the session mode; the next frame runs that mode's schedule.
    pub fn set_mode(&mut self, mode: SessionMode) {
        self.mode = mode;
    }

    /// Connects a frame feed for the following frames: a new session, whose optimization starts afresh
    /// (`optimize::start_session_optimization`).
    pub fn attach_feed(&mut self, feed: FrameFeed) {
        self.world.insert_resource(feed);
        let mut status = self.world.resource_mut::<FeedStatus>();
        status.ended = false;
        status.feeds += 1;
        crate::optimize::start_session_optimization(&mut self.world);
    }

    /// Feeds frames held in memory (frames made by an experiment, or by a test), then ends the feed.
    pub fn attach_frames(&mut self, frames: impl IntoIterator<Item = dgsg_components::Frame>) {
        let (sender, receiver) = crossbeam_channel::unbounded();
        for frame in frames {
            // The receiver lives in `self` below, so the send cannot fail.
            let _ = sender.send(dgsg_components::FeedItem::Frame(Box::new(frame)));
        }
        self.attach_feed(FrameFeed { receiver });
    }

    fn build_schedule(&self, mode: SessionMode) -> Result<Schedule, EngineError> {
        let order = &self.orders[&mode];
        let mut schedule = Schedule::new(mode);
        schedule.set_executor(MultiThreadedExecutor::new());
        for (i, &stage) in order.iter().enumerate() {
            schedule.configure_sets(StageEdge::Enter(stage).before(stage));
            schedule.configure_sets(stage.before(StageEdge::Exit(stage)));
            if let Some(&next) = order.get(i + 1) {
                schedule.configure_sets(StageEdge::Exit(stage).before(StageEdge::Enter(next)));
            }
            // The Refine, Graph and Log stages also run once when the feed ends: a revisit's localized
            // refinement, then the session's final graph.
            if SESSION_END_STAGES.contains(&stage) {
                schedule.configure_sets(stage.run_if(crate::frame_present_or_session_end));
            } else if stage != Stage::Ingest {
                schedule.configure_sets(stage.run_if(crate::frame_present));
            }
            // Held-out frames of a mapping session are for evaluation only: they never reach the map.
            if mode == SessionMode::Mapping && MAPPING_STAGES.contains(&stage) {
                schedule.configure_sets(stage.run_if(crate::frame_not_held_out));
            }
            if mode == SessionMode::Revisit && REVISIT_STAGES.contains(&stage) {
                schedule.configure_sets(stage.run_if(crate::frame_absent_or_not_held_out));
            }
            schedule.add_systems(crate::timing::enter_stage(stage).in_set(StageEdge::Enter(stage)));
            schedule.add_systems(crate::timing::exit_stage(stage).in_set(StageEdge::Exit(stage)));
        }
        // Messages written last frame are readable this frame, then dropped: the standard double buffer.
        if let Some(&first) = order.first() {
            schedule.add_systems(message_update_system.in_set(StageEdge::Enter(first)));
        }
        for entry in &self.entries {
            let runs_here = match entry.modes {
                Modes::All => true,
                Modes::Only(m) => m == mode,
            };
            if !runs_here {
                continue;
            }
            if !order.contains(&entry.stage) {
                let anywhere = self.orders.values().any(|o| o.contains(&entry.stage));
                if !anywhere || matches!(entry.modes, Modes::Only(_)) {
                    return Err(EngineError::OrphanStage(entry.stage.name().into()));
                }
                continue;
            }
            let systems = (entry.factory)().in_set(entry.stage);
            match &entry.name {
                Some(name) => schedule.add_systems(systems.in_set(DefaultSystem(name.clone()))),
                None => schedule.add_systems(systems),
            };
        }
        Ok(schedule)
    }

    /// Builds the schedules now (otherwise the first frame does), so configuration errors surface early.
    pub fn finalize(&mut self) -> Result<(), EngineError> {
        for mode in SessionMode::ALL {
            if !self.schedules.contains_key(&mode) {
                let schedule = self.build_schedule(mode)?;
                self.schedules.insert(mode, schedule);
            }
        }
        Ok(())
    }

    /// Runs one frame of the current mode's schedule. `Ok(false)` when the feed had no frame left.
    pub fn step(&mut self) -> Result<bool, EngineError> {
        self.finalize()?;
        let schedule = self.schedules.get_mut(&self.mode).expect("built by finalize");
        schedule.run(&mut self.world);
        // Whatever a later stage or a plug-in changed, the scene mirrors the world between frames.
        crate::scene::sync_splat_scene(&mut self.world);
        // Removed-component records are kept for two frames, then dropped (without this they would pile up).
        self.world.clear_trackers();
        let status = self.world.resource::<FeedStatus>();
        if let Some(error) = status.error.clone() {
            return Err(EngineError::Source(error));
        }
        let processed = self.world.resource::<CurrentFrame>().frame.is_some();
        let mut timings = self.world.resource_mut::<StageTimings>();
        if processed {
            timings.finish_frame();
        } else {
            timings.finish_session_end(&SESSION_END_STAGES);
        }
        Ok(processed)
    }

    /// Runs frames until the feed ends; calls `on_frame` after each.
    pub fn run_feed(&mut self, mut on_frame: impl FnMut(&Engine)) -> Result<usize, EngineError> {
        let mut frames = 0;
        while self.step()? {
            frames += 1;
            on_frame(self);
        }
        Ok(frames)
    }

    /// Runs frames until the feed ends or `stop` is set (checked before each frame, so the frame in
    /// progress completes); calls `on_frame` after each.
    pub fn run_feed_until(
        &mut self,
        stop: &std::sync::atomic::AtomicBool,
        mut on_frame: impl FnMut(&Engine),
    ) -> Result<FeedEnd, EngineError> {
        loop {
            if stop.load(std::sync::atomic::Ordering::Relaxed) {
                return Ok(FeedEnd::Stopped);
            }
            if !self.step()? {
                return Ok(FeedEnd::Ended);
            }
            on_frame(self);
        }
    }
}

/// How [`Engine::run_feed_until`] returned.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FeedEnd {
    /// The feed had no frame left (the session's final step ran).
    Ended,
    /// The stop flag was set first.
    Stopped,
}

fn order_names(order: &[Stage]) -> String {
    order.iter().map(|s| s.name()).collect::<Vec<_>>().join(" → ")
}
