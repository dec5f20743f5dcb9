//! The scene graph as a document: `graph.json` (node id, category, caption, role, centre, size, parent,
//! children, relation, best-view pose) — the form a reasoner sends to a VLM — and its indented tree for
//! `dgsg graph`, streamed in O(nodes) memory with parent cycles reported.

use anyhow::Context;
use bevy_ecs::entity::Entity;
use bevy_ecs::world::World;
use dgsg_components::graph::{GraphNode, GraphParent, NodeOf, ParentRelation, Relation, Role};
use dgsg_components::instance::InstanceId;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::Path;

pub const GRAPH_FILE: &str = "graph.json";
pub const GRAPH_FORMAT: &str = "dgsg-scene-graph";
pub const GRAPH_VERSION: u32 = 1;

/// A camera pose: position and camera-to-world rotation (OpenCV camera axes), quaternion x, y, z, w.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BestViewRecord {
    /// The session (its ordinal in the recording, 0 the first) and the frame in it.
    #[serde(default)]
    pub session: u32,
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
                            session: b.view.session,
                            frame: b.view.frame,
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
        let text = dgsg_components::textfile::read_text_file(&file, dgsg_components::textfile::MAX_DOCUMENT_BYTES)
            .with_context(|| format!("reading {}", file.display()))?;
        let doc: GraphDocument = serde_json::from_str(&text).with_context(|| format!("parsing {}", file.display()))?;
        if doc.format != GRAPH_FORMAT {
            anyhow::bail!("{}: `format` is \"{}\", expected \"{GRAPH_FORMAT}\"", file.display(), doc.format);
        }
        if doc.version > GRAPH_VERSION {
            anyhow::bail!("{}: `version` is {}, this dgsg reads up to {GRAPH_VERSION}", file.display(), doc.version);
        }
        Ok(doc)
    }

    /// The graph as an indented tree under its root, one node per line (see [`write_tree`](Self::write_tree)).
    pub fn tree(&self) -> String {
        let mut out = Vec::new();
        // Writing to a `Vec` cannot fail, and every line is built from `str`s.
        let _ = self.write_tree(&mut out);
        String::from_utf8_lossy(&out).into_owned()
    }

    /// Writes the graph as an indented tree under its root, one node per line, depth first, following each
    /// node's `parent` (a parent missing from the document, as in a hand-edited file, leaves its children at
    /// the root). Memory is O(nodes) whatever the depth: an explicit stack, and indentation capped at
    /// [`MAX_INDENT_DEPTH`] levels, deeper lines showing their depth as a number. Nodes no parent chain leads
    /// from the root to (a parent cycle, and what hangs below one) follow in a section of their own, and the
    /// report names the cycles.
    pub fn write_tree(&self, out: &mut dyn Write) -> std::io::Result<TreeReport> {
        let forest = Forest::new(&self.nodes);
        writeln!(out, "root ({} nodes)", self.nodes.len())?;
        let mut reached = vec![false; self.nodes.len()];
        for &root in &forest.roots {
            self.write_subtree(out, &forest, root, &mut reached)?;
        }
        let cycles = forest.cycles(&reached);
        if cycles.is_empty() {
            return Ok(TreeReport::default());
        }
        let in_cycles: usize = cycles.iter().map(Vec::len).sum();
        let outside = reached.iter().filter(|r| !**r).count();
        writeln!(
            out,
            "not under the root ({outside} nodes): {} parent cycle(s), and {} nodes below them",
            cycles.len(),
            outside - in_cycles
        )?;
        let mut report = TreeReport { cycles: Vec::new(), outside };
        for cycle in cycles {
            let ids: Vec<u32> = cycle.iter().map(|&i| self.nodes[i].id).collect();
            let chain: Vec<String> = ids.iter().chain(ids.first()).map(|id| format!("#{id}")).collect();
            writeln!(out, "  parent cycle {} (each node's parent is the next)", chain.join(" → "))?;
            self.write_subtree(out, &forest, cycle[0], &mut reached)?;
            report.cycles.push(ids);
        }
        Ok(report)
    }

    /// The nodes under `start` (itself included, at depth 1), each at most once.
    fn write_subtree(
        &self,
        out: &mut dyn Write,
        forest: &Forest,
        start: usize,
        reached: &mut [bool],
    ) -> std::io::Result<()> {
        let mut stack = vec![(start, 1usize)];
        while let Some((i, depth)) = stack.pop() {
            if std::mem::replace(&mut reached[i], true) {
                continue; // the way back into a parent cycle
            }
            write_node_line(out, &self.nodes[i], depth)?;
            stack.extend(forest.children[i].iter().rev().map(|&c| (c, depth + 1)));
        }
        Ok(())
    }
}

/// `dgsg graph`: the tree on standard output, streamed. A document with parent cycles is printed whole (the
/// cycles in a section of their own) and is then an error naming them, so scripts notice a damaged file. A
/// closed pipe (`dgsg graph run | head`) ends the output quietly.
pub fn print_tree(doc: &GraphDocument, file: &Path) -> anyhow::Result<()> {
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    let written = doc.write_tree(&mut out).and_then(|report| out.flush().map(|()| report));
    let report = match written {
        Ok(report) => report,
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => return Ok(()),
        Err(e) => return Err(e).context("writing the tree to standard output"),
    };
    if report.cycles.is_empty() {
        return Ok(());
    }
    let cycles: Vec<String> =
        report.cycles.iter().map(|ids| ids.iter().map(|id| format!("#{id}")).collect::<Vec<_>>().join(" → ")).collect();
    anyhow::bail!(
        "{}: the parents of {} nodes form {} cycle(s) ({}), so {} nodes are not under the root; they are printed after the tree",
        file.display(),
        report.cycles.iter().map(Vec::len).sum::<usize>(),
        cycles.len(),
        cycles.join("; "),
        report.outside
    )
}

/// Indentation is shown for at most this many levels (two spaces each): deeper lines carry their depth as
/// a number instead, so a long parent chain prints in lines of bounded length. 64 levels are far deeper
/// than any room (floor, furniture, shelf, box, object) while still fitting a terminal.
pub const MAX_INDENT_DEPTH: usize = 64;

/// What [`GraphDocument::write_tree`] could not place under the root.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TreeReport {
    /// Each parent cycle's node ids, in parent order from the node listed first in the document.
    pub cycles: Vec<Vec<u32>>,
    /// Nodes not under the root: those of the cycles and those below them.
    pub outside: usize,
}

fn write_node_line(out: &mut dyn Write, node: &NodeRecord, depth: usize) -> std::io::Result<()> {
    const INDENT: [u8; 2 * MAX_INDENT_DEPTH] = [b' '; 2 * MAX_INDENT_DEPTH];
    out.write_all(&INDENT[..2 * depth.min(MAX_INDENT_DEPTH)])?;
    if depth > MAX_INDENT_DEPTH {
        write!(out, "[depth {depth}] ")?;
    }
    let relation = match node.relation {
        Some(Relation::Supported) => " on parent",
        Some(Relation::Contained) => " in parent",
        None => "",
    };
    let [cx, cy, cz] = node.center;
    writeln!(
        out,
        "#{} {} [{}{relation}] at ({cx:.2}, {cy:.2}, {cz:.2}): {}",
        node.id,
        node.category,
        node.role.name(),
        node.caption
    )
}

/// The parent links of a document as child lists, by position in `nodes`.
struct Forest {
    /// Nodes without a parent in the document, by id.
    roots: Vec<usize>,
    /// Each node's children, by id.
    children: Vec<Vec<usize>>,
    /// Each node's parent, when the document has it.
    parent: Vec<Option<usize>>,
}

impl Forest {
    fn new(nodes: &[NodeRecord]) -> Self {
        let position: HashMap<u32, usize> = nodes.iter().enumerate().map(|(i, n)| (n.id, i)).collect();
        let parent: Vec<Option<usize>> =
            nodes.iter().map(|n| n.parent.and_then(|p| position.get(&p).copied())).collect();
        let mut children = vec![Vec::new(); nodes.len()];
        let mut roots = Vec::new();
        for (i, p) in parent.iter().enumerate() {
            match p {
                Some(p) => children[*p].push(i),
                None => roots.push(i),
            }
        }
        let by_id = |list: &mut Vec<usize>| list.sort_by_key(|&i| (nodes[i].id, i));
        by_id(&mut roots);
        children.iter_mut().for_each(by_id);
        Self { roots, children, parent }
    }

    /// The parent cycles among the nodes not `reached` from the roots (every such node's parent chain
    /// ends in one), each as positions in parent order.
    fn cycles(&self, reached: &[bool]) -> Vec<Vec<usize>> {
        // 0: not looked at, 1: on the chain being followed, 2: done.
        let mut state: Vec<u8> = reached.iter().map(|&r| if r { 2 } else { 0 }).collect();
        let mut cycles = Vec::new();
        for start in 0..state.len() {
            let mut chain = Vec::new();
            let mut at = Some(start);
            while let Some(i) = at.filter(|&i| state[i] == 0) {
                state[i] = 1;
                chain.push(i);
                at = self.parent[i];
            }
            if let Some(i) = at.filter(|&i| state[i] == 1) {
                let from = chain.iter().position(|&c| c == i).unwrap_or(0);
                let mut cycle = chain[from..].to_vec();
                // From the node listed first, so the report does not depend on where the search entered.
                let first = cycle.iter().enumerate().min_by_key(|(_, i)| **i).map_or(0, |(k, _)| k);
                cycle.rotate_left(first);
                cycles.push(cycle);
            }
            chain.iter().for_each(|&i| state[i] = 2);
        }
        cycles
    }
}
