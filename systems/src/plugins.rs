//! The default pipeline as plug-ins, each registering its systems in the stages they belong to and owning
//! (initializing) its resources. [`DefaultPlugins`] adds them all; an experiment adds some, or replaces
//! their systems by name ([`Engine::replace_system`]).
//!
//! | plug-in | stages | resources |
//! | --- | --- | --- |
//! | [`MappingPlugin`] | Integrate, Associate, Densify, Optimize | voxel grid, instances, keyframes, merges |
//! | [`EvaluationPlugin`] | Ingest (mapping sessions) | the held-out views |
//! | [`GraphPlugin`] | Perceive (archiving views), Graph | the view archive, the graph's state |
//! | [`RelocalizationPlugin`] | Relocalize | the tracking state, the coarse localizer |
//! | [`ChangePlugin`] | DetectChange, Refine | the change log, removed instances, the revisit's keyframes |
//! | [`MindPlugin`] | Reason | the grounding request and response messages |

use bevy_ecs::prelude::*;
use dgsg_components::instance::InstanceIndex;
use dgsg_components::keyframe::{KeyframeState, ViewArchive};
use dgsg_components::voxel::{FrameVoxels, VoxelIndex};
use dgsg_components::{SessionMode, Stage};

use crate::engine::{DefaultSystem, Engine, Plugin};

/// Instance-aware mapping (paper Sec. III-B, III-C): voxel integration, association, densification and
/// multi-view optimization with pruning. The Gaussian scene is synchronized after Densify (Optimize renders
/// the new Gaussians) and after the optimizer's pruning (the removal of emptied instances reads it).
pub struct MappingPlugin;

impl Plugin for MappingPlugin {
    fn build(&self, engine: &mut Engine) {
        engine
            .init_resource::<VoxelIndex>()
            .init_resource::<FrameVoxels>()
            .init_resource::<InstanceIndex>()
            .init_resource::<KeyframeState>()
            .init_resource::<crate::associate::PendingMerges>()
            .init_resource::<dgsg_components::voxel::FrameAssociations>()
            .init_resource::<dgsg_components::voxel::DensifyRegion>();
        // A frame without a pose (one that relocalization lost) updates nothing.
        engine.add_default_system_with("integrate", Stage::Integrate, || {
            crate::integrate::integrate_frame.run_if(crate::frame_posed)
        });
        // Association, then the merges it found, before Densify links new Gaussians to instances.
        engine.add_default_system_with("associate", Stage::Associate, || {
            (crate::associate::associate_observations, crate::associate::merge_instances)
                .chain()
                .run_if(crate::frame_posed)
        });
        engine.add_default_system_with("densify", Stage::Densify, || {
            crate::densify::densify_new_voxels.run_if(crate::frame_posed)
        });
        engine.add_default_system_with("relabel", Stage::Densify, || {
            crate::densify::relabel_observed_gaussians.run_if(crate::frame_posed)
        });
        engine.add_systems_with(Stage::Densify, || {
            crate::scene::sync_splat_scene.after(DefaultSystem::named("densify")).after(DefaultSystem::named("relabel"))
        });
        engine.add_default_system("optimize", Stage::Optimize, crate::optimize::optimize_map);
        // The optimizer's despawns are flushed and mirrored, then instances left without Gaussians go.
        engine.add_default_system_with("remove_emptied_instances", Stage::Optimize, || {
            (crate::scene::sync_splat_scene, crate::instances::remove_emptied_instances)
                .chain()
                .after(DefaultSystem::named("optimize"))
        });
    }
}

/// The held-out views of mapping sessions (every `keyframe.holdout_every`-th frame, which the mapping
/// stages skip), kept for the reconstruction metrics; a revisit's likewise (the updating stages skip them),
/// with the map as the revisit found it.
pub struct EvaluationPlugin;

impl Plugin for EvaluationPlugin {
    fn build(&self, engine: &mut Engine) {
        engine.init_resource::<crate::evaluate::HeldOutViews>().init_resource::<crate::evaluate::RevisitHeldOut>();
        engine.add_systems_to_with(SessionMode::Mapping, Stage::Ingest, || {
            crate::evaluate::keep_held_out_view.after(DefaultSystem::named("ingest"))
        });
        engine.add_systems_to_with(SessionMode::Revisit, Stage::Ingest, || {
            crate::evaluate::keep_revisit_held_out_view.after(DefaultSystem::named("ingest"))
        });
    }
}

/// The hierarchical scene graph (paper Sec. III-D): views archived as they are perceived, nodes built every
/// `graph.every_frames` frames and at each session's end.
pub struct GraphPlugin;

impl Plugin for GraphPlugin {
    fn build(&self, engine: &mut Engine) {
        engine.init_resource::<ViewArchive>().init_resource::<crate::graph::GraphState>();
        // Held-out frames never reach the map, so no instance has its best view there.
        engine.add_systems_to_with(SessionMode::Mapping, Stage::Perceive, || {
            crate::graph::archive_view.run_if(crate::frame_not_held_out).after(DefaultSystem::named("perceive"))
        });
        // A revisit frame is archived with its relocalized pose, once it has one (a lost frame is not).
        engine.add_systems_to_with(SessionMode::Revisit, Stage::Relocalize, || {
            crate::graph::archive_view.after(DefaultSystem::named("relocalize"))
        });
        engine.add_default_system_with("graph", Stage::Graph, || {
            crate::graph::build_scene_graph.run_if(crate::graph::graph_build_due)
        });
    }
}

/// Relocalization of revisit frames (paper Sec. III-E): a coarse pose from the configured localizer (or from
/// tracking), Gaussian pose refinement, the failure test. The `onnx` localizer is inserted by the shell as a
/// `CoarseLocalizerBackend`; `prior` is inserted here; `retrieval` is built in.
pub struct RelocalizationPlugin;

impl Plugin for RelocalizationPlugin {
    fn build(&self, engine: &mut Engine) {
        let config = engine.config().reloc.clone();
        engine
            .init_resource::<ViewArchive>()
            .init_resource::<dgsg_components::reloc::Relocalization>()
            .insert_resource(crate::reloc::RetrievalFallback(crate::reloc::retrieval::RetrievalLocalizer::new(
                config.top_k,
            )));
        if let Some(localizer) = crate::reloc::built_in_localizer(&config) {
            engine.insert_resource(dgsg_components::reloc::CoarseLocalizerBackend(localizer));
        }
        engine.add_default_system("relocalize", Stage::Relocalize, crate::reloc::relocalize_frame);
    }
}

/// Change detection on revisits (paper Sec. III-E, "Dynamic Detection and Refinement"): consistency of the
/// instances in view, evidence over frames, removals; the scene is re-extracted after them, so the stages
/// that follow see the map without what was removed.
pub struct ChangePlugin;

impl Plugin for ChangePlugin {
    fn build(&self, engine: &mut Engine) {
        engine
            .init_resource::<dgsg_components::change::ChangeLog>()
            .init_resource::<crate::change::PendingRemovals>()
            .init_resource::<crate::change::identity::RemovedInstances>()
            .init_resource::<crate::change::identity::SettledAdditions>()
            .init_resource::<crate::change::local_refine::RevisitRefinement>();
        engine.add_default_system_with("detect_change", Stage::DetectChange, || {
            (
                crate::change::check_consistency,
                crate::change::removal::apply_removals,
                crate::change::identity::settle_additions,
                crate::scene::sync_splat_scene,
            )
                .chain()
                .run_if(crate::frame_posed)
        });
        // A revisit densifies only what is new: residual detections and what removals uncovered.
        engine.add_systems_to_with(SessionMode::Revisit, Stage::Densify, || {
            crate::change::identity::residual_densify_region
                .run_if(crate::frame_posed)
                .before(DefaultSystem::named("densify"))
        });
        // When a revisit ends, the unconfirmed instances' copies of the surfaces go before anything fits them.
        engine.add_systems_to_with(SessionMode::Revisit, Stage::Refine, || {
            (crate::change::unconfirmed::drop_unconfirmed_reseeds, crate::scene::sync_splat_scene)
                .chain()
                .run_if(crate::session_ended)
                .before(DefaultSystem::named("refine"))
        });
        // Keyframes through the revisit; the localized refinement once it ends.
        engine.add_default_system_with("refine", Stage::Refine, || {
            (
                crate::change::local_refine::keep_revisit_keyframe.run_if(crate::frame_posed),
                crate::change::local_refine::refine_update_region,
            )
                .chain()
        });
    }
}

/// Mapping, evaluation, relocalization, change detection and the scene graph: the pipeline `dgsg run`
/// replays with.
/// The 3D Gaussian Mind's live side (paper Sec. III-F): queries sent as [`GroundingRequest`] messages are
/// answered in the Reason stage against the graph of that frame.
///
/// [`GroundingRequest`]: crate::mind::live::GroundingRequest
pub struct MindPlugin;

impl Plugin for MindPlugin {
    fn build(&self, engine: &mut Engine) {
        bevy_ecs::message::MessageRegistry::register_message::<crate::mind::live::GroundingRequest>(&mut engine.world);
        bevy_ecs::message::MessageRegistry::register_message::<crate::mind::live::GroundingResponse>(&mut engine.world);
        engine.add_default_system("reason", Stage::Reason, crate::mind::live::answer_queries);
    }
}

pub struct DefaultPlugins;

impl Plugin for DefaultPlugins {
    fn build(&self, engine: &mut Engine) {
        engine
            .add_plugin(MappingPlugin)
            .add_plugin(EvaluationPlugin)
            .add_plugin(RelocalizationPlugin)
            .add_plugin(ChangePlugin)
            .add_plugin(GraphPlugin)
            .add_plugin(MindPlugin);
    }
}
