//! The scene graph as a document: `graph.json` (node id, category, caption, role, centre, size, parent,
//! children, relation, best-view pose) — the form a reasoner sends to a VLM — and its indented tree for
//! `dgsg graph`.

use anyhow::Context;
use bevy_ecs::entity::Entity;
use bevy_ecs::world::World;
use dgsg_components::graph::{GraphNode, GraphParent, NodeOf, ParentRelation, Relation, Role};
use dgsg_components::instance::InstanceId;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

pub const GRAPH_FILE: &str = "graph.json";
pub const GRAPH_FORMAT: &str = "dgsg-scene-graph";
pub const GRAPH_VERSION: u32 = 1;

/// A camera pose: position and camera-to-world rotation (OpenCV camera axes), quaternion x, y, z, w.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BestViewRecord {
    pub frame: usize,
    pub position: [f32; 3],
    pub rotation_xyzw: [f32; 4],
    pub quality: f32,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NodeRecord {
    /// The instance id (the same id the map's PLY and the instance summary use).
    pub id: u32,
    pub category: String,
    pub caption: String,
    pub role: Role,
    /// Metres, world frame (Z up).
    pub center: [f32; 3],
    /// Box extent along x, y, z in metres.
    pub size: [f32; 3],
    pub parent: Option<u32>,
    pub children: Vec<u32>,
    /// How the node relates to its parent ("contained" or "supported"); absent at the root.
    pub relation: Option<Relation>,
    pub best_view: Option<BestViewRecord>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GraphDocument {
    pub format: String,
    pub version: u32,
    /// Nodes sorted by id.
    pub nodes: Vec<NodeRecord>,
}

impl GraphDocument {
    /// The graph as the world holds it now.
    pub fn from_world(world: &mut World) -> Self {
        let mut ids = world.query::<(Entity, &InstanceId)>();
        let id_of_instance: HashMap<Entity, u32> = ids.iter(world).map(|(e, id)| (e, id.0)).collect();
        let mut query = world.query::<(Entity, &GraphNode, &NodeOf, Option<&GraphParent>, Option<&ParentRelation>)>();
        let rows: Vec<_> = query.iter(world).collect();
        let id_of_node: HashMap<Entity, u32> =
            rows.iter().filter_map(|(e, _, of, ..)| id_of_instance.get(&of.0).map(|&id| (*e, id))).collect();
        let mut nodes: BTreeMap<u32, NodeRecord> = BTreeMap::new();
        for (entity, node, _, parent, relation) in &rows {
            let Some(&id) = id_of_node.get(entity) else {
                continue;
            };
            let parent = parent.and_then(|p| id_of_node.get(&p.0).copied());
            nodes.insert(
                id,
                NodeRecord {
                    id,
                    category: node.category.clone(),
                    caption: node.caption.clone(),
                    role: node.role,
                    center: node.center.to_array(),
                    size: (node.aabb_max - node.aabb_min).to_array(),
                    parent,
                    children: Vec::new(),
                    relation: parent.and(relation.map(|r| r.0)),
                    best_view: node.best_view.map(|b| {
                        let q = glam::Quat::from_mat3a(&b.world_from_camera.matrix3).normalize();
                        BestViewRecord {
                            frame: b.frame_index,
                            position: b.world_from_camera.translation.to_array(),
                            rotation_xyzw: q.to_array(),
                            quality: b.quality,
                        }
                    }),
                },
            );
        }
        let edges: Vec<(u32, u32)> = nodes.values().filter_map(|n| n.parent.map(|p| (p, n.id))).collect();
        for (parent, child) in edges {
            if let Some(p) = nodes.get_mut(&parent) {
                p.children.push(child);
            }
        }
        Self { format: GRAPH_FORMAT.into(), version: GRAPH_VERSION, nodes: nodes.into_values().collect() }
    }

    pub fn write(&self, path: &Path) -> anyhow::Result<()> {
        crate::atomic::write_json_atomic(path, self).with_context(|| format!("writing {}", path.display()))
    }

    /// Reads a `graph.json`, or the one in a run folder.
    pub fn read(path: &Path) -> anyhow::Result<Self> {
        let file = if path.is_dir() { path.join(GRAPH_FILE) } else { path.to_path_buf() };
        let text = std::fs::read_to_string(&file).with_context(|| format!("reading {}", file.display()))?;
        let doc: GraphDocument = serde_json::from_str(&text).with_context(|| format!("parsing {}", file.display()))?;
        if doc.format != GRAPH_FORMAT {
            anyhow::bail!("{}: `format` is \"{}\", expected \"{GRAPH_FORMAT}\"", file.display(), doc.format);
        }
        if doc.version > GRAPH_VERSION {
            anyhow::bail!("{}: `version` is {}, this dgsg reads up to {GRAPH_VERSION}", file.display(), doc.version);
        }
        Ok(doc)
    }

    /// The graph as an indented tree under its root, one node per line.
    pub fn tree(&self) -> String {
        let by_id: HashMap<u32, &NodeRecord> = self.nodes.iter().map(|n| (n.id, n)).collect();
        let mut out = format!("root ({} nodes)\n", self.nodes.len());
        // A parent missing from the document (a hand-edited file) leaves its children at the root.
        let roots: Vec<&NodeRecord> =
            self.nodes.iter().filter(|n| n.parent.is_none_or(|p| !by_id.contains_key(&p))).collect();
        let mut stack: Vec<(&NodeRecord, usize)> = roots.into_iter().rev().map(|n| (n, 1)).collect();
        let mut seen = std::collections::HashSet::new();
        while let Some((node, depth)) = stack.pop() {
            if !seen.insert(node.id) {
                continue; // a cycle in a hand-edited file
            }
            let relation = match node.relation {
                Some(Relation::Supported) => " on parent",
                Some(Relation::Contained) => " in parent",
                None => "",
            };
            let [cx, cy, cz] = node.center;
            out.push_str(&format!(
                "{}#{} {} [{}{relation}] at ({cx:.2}, {cy:.2}, {cz:.2}): {}\n",
                "  ".repeat(depth),
                node.id,
                node.category,
                node.role.name(),
                node.caption
            ));
            let mut children: Vec<&NodeRecord> = node.children.iter().filter_map(|c| by_id.get(c).copied()).collect();
            children.sort_by_key(|c| c.id);
            stack.extend(children.into_iter().rev().map(|c| (c, depth + 1)));
        }
        out
    }
}
