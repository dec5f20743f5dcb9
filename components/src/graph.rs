//! Components of a scene-graph node and the parent/child relationship between nodes.

use bevy_ecs::component::Component;
use bevy_ecs::entity::Entity;
use glam::{Affine3A, Vec3};
use serde::{Deserialize, Serialize};

/// Categories whose footprint is round for nearly every instance (`graph.round_categories`' default):
/// drinkware, containers turned on a wheel or moulded round, potted plants (the foliage grows round about its
/// pot) and round fruit. A phrase is also matched by its last word ("water bottle" → bottle).
pub const ROUND_CATEGORIES: &[&str] = &[
    "apple", "ball", "bin", "bottle", "bowl", "bucket", "can", "cup", "glass", "jar", "mug", "orange", "plant",
    "plate", "pot", "tumbler", "vase",
];

/// The paper's three node roles.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// Furniture that holds or supports other objects (table, shelf, cabinet).
    #[serde(alias = "Asset")]
    Asset,
    /// Objects that stand alone (chair, lamp, plant).
    #[serde(alias = "Standalone")]
    Standalone,
    /// Small objects that rest on or in an Asset (mug, book).
    #[default]
    #[serde(alias = "Ordinary")]
    Ordinary,
}

impl Role {
    /// "asset", "standalone" or "ordinary", in any case.
    pub fn from_name(name: &str) -> Option<Role> {
        match name.trim().to_ascii_lowercase().as_str() {
            "asset" => Some(Role::Asset),
            "standalone" => Some(Role::Standalone),
            "ordinary" => Some(Role::Ordinary),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Role::Asset => "asset",
            Role::Standalone => "standalone",
            Role::Ordinary => "ordinary",
        }
    }
}

/// How an Ordinary node relates to its Asset parent.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Relation {
    /// Inside the Asset's box.
    Contained,
    /// Above the Asset's top.
    Supported,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BestView {
    pub view: crate::keyframe::ViewKey,
    pub world_from_camera: Affine3A,
    pub quality: f32,
}

#[derive(Component, Clone, Debug, PartialEq)]
pub struct GraphNode {
    pub center: Vec3,
    pub aabb_min: Vec3,
    pub aabb_max: Vec3,
    pub category: String,
    pub caption: String,
    pub role: Role,
    pub best_view: Option<BestView>,
}

/// The instance a node stands for.
#[derive(Component, Clone, Copy, Debug, PartialEq, Eq)]
pub struct NodeOf(pub Entity);

/// Parent edge of a node (absent for nodes that hang from the root).
#[derive(Component, Clone, Copy, Debug, PartialEq, Eq)]
#[relationship(relationship_target = GraphChildren)]
pub struct GraphParent(pub Entity);

/// What the parent edge stands for; present with `GraphParent`.
#[derive(Component, Clone, Copy, Debug, PartialEq, Eq)]
pub struct ParentRelation(pub Relation);

/// The children of a node, kept by bevy from the children's `GraphParent`.
#[derive(Component, Debug, Default)]
#[relationship_target(relationship = GraphParent)]
pub struct GraphChildren(Vec<Entity>);

impl GraphChildren {
    pub fn entities(&self) -> &[Entity] {
        &self.0
    }
}
