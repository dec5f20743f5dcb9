//! `dgsg graph` on documents a run would not write: a very deep parent chain prints in bounded memory, and
//! a parent cycle is reported with its node ids instead of its nodes silently disappearing.

use dgsg::graph::{GRAPH_FORMAT, GRAPH_VERSION, GraphDocument, MAX_INDENT_DEPTH, NodeRecord};
use dgsg_components::graph::{Relation, Role};
use std::path::Path;
use std::process::Command;

fn node(id: u32, parent: Option<u32>, children: Vec<u32>) -> NodeRecord {
    NodeRecord {
        id,
        category: "box".into(),
        caption: format!("box {id}"),
        role: if parent.is_some() { Role::Ordinary } else { Role::Asset },
        center: [1.0, 2.0, 0.5],
        size: [0.1, 0.1, 0.1],
        parent,
        children,
        relation: parent.map(|_| Relation::Supported),
        best_view: None,
    }
}

fn write_graph(dir: &Path, nodes: Vec<NodeRecord>) -> std::path::PathBuf {
    let doc = GraphDocument { format: GRAPH_FORMAT.into(), version: GRAPH_VERSION, nodes };
    let path = dir.join("graph.json");
    doc.write(&path).unwrap();
    path
}

/// `dgsg graph <file>` with its address space limited to `limit_mib` (so a printer that holds the whole
/// tree, or an indent per level, is killed instead of swapping), stdout to `out`.
fn dgsg_graph_limited(file: &Path, out: &Path, limit_mib: u64) -> std::process::Output {
    Command::new("sh")
        .arg("-c")
        .arg(format!("ulimit -v {} && exec \"$0\" graph \"$1\" > \"$2\"", limit_mib * 1024))
        .arg(env!("CARGO_BIN_EXE_dgsg"))
        .arg(file)
        .arg(out)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap()
}

#[test]
fn a_100k_node_parent_chain_prints_in_bounded_memory() {
    const N: u32 = 100_000;
    let dir = tempfile::tempdir().unwrap();
    let nodes =
        (1..=N).map(|id| node(id, (id > 1).then(|| id - 1), if id < N { vec![id + 1] } else { vec![] })).collect();
    let file = write_graph(dir.path(), nodes);
    let out = dir.path().join("tree.txt");
    // 1 GiB of address space: the document and its index need tens of MB; the old printer needed
    // N² = 10¹⁰ bytes of indentation.
    let output = dgsg_graph_limited(&file, &out, 1024);
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let text = std::fs::read_to_string(&out).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), N as usize + 1, "the root line and one line per node");
    assert_eq!(lines[0], format!("root ({N} nodes)"));
    assert!(lines[1].starts_with("  #1 box [asset]"), "{}", lines[1]);
    let indent = " ".repeat(2 * MAX_INDENT_DEPTH);
    assert!(lines[MAX_INDENT_DEPTH].starts_with(&format!("{indent}#{MAX_INDENT_DEPTH} ")), "{}", lines[64]);
    let deepest = lines[N as usize];
    assert!(deepest.starts_with(&format!("{indent}[depth {N}] #{N} box")), "{deepest}");
    assert!(lines.iter().all(|l| l.len() < 2 * MAX_INDENT_DEPTH + 100), "every line is bounded");
}

#[test]
fn a_parent_cycle_is_reported_with_its_node_ids_and_no_node_is_dropped() {
    let dir = tempfile::tempdir().unwrap();
    // #10 is the root's; #1 → #2 → #3 → #1 are each other's parents; #4 rests on #1, below the cycle.
    let nodes = vec![
        node(1, Some(2), vec![3, 4]),
        node(2, Some(3), vec![1]),
        node(3, Some(1), vec![2]),
        node(4, Some(1), vec![]),
        node(10, None, vec![]),
    ];
    let file = write_graph(dir.path(), nodes);
    let output = Command::new(env!("CARGO_BIN_EXE_dgsg")).args(["graph"]).arg(&file).output().unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "a damaged graph is an error\n{stdout}");
    assert!(stderr.contains("graph.json") && stderr.contains("#1 → #2 → #3") && stderr.contains("cycle"), "{stderr}");
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines[0], "root (5 nodes)");
    assert!(lines[1].starts_with("  #10 box"), "{stdout}");
    assert!(lines[2].starts_with("not under the root (4 nodes)"), "{stdout}");
    assert!(lines[3].contains("parent cycle #1 → #2 → #3 → #1"), "{stdout}");
    for id in [1, 2, 3, 4] {
        assert_eq!(
            lines.iter().filter(|l| l.trim_start().starts_with(&format!("#{id} box"))).count(),
            1,
            "#{id}\n{stdout}"
        );
    }
}
