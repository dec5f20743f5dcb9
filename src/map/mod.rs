//! Maps that outlive the process: a versioned map folder (docs/FORMATS.md, "The map folder").
//!
//! ```text
//! MAP/
//!   manifest.json          format, version, dgsg version, config hash, sessions, counts, current generation
//!   gen-000002/            the current generation (the previous one is kept until the next save)
//!     contents.json        every file of the generation with its size and CRC-32
//!     gaussians.ply        INRIA 3DGS layout + instance_id
//!     gaussian_state.bin   per Gaussian: session, seeding voxel; Adam moments
//!     voxels.bin           the probabilistic voxel grid
//!     instances.json, observations.bin, graph.json, keyframes.json + keyframes/, views.json + views/,
//!     changes.json, removed.bin, state.json, history.json, config.toml
//! ```
//!
//! A save never touches the current generation: it writes the next one under a hidden staging name,
//! fsyncs every file and the folder, renames it into place, then replaces `manifest.json` atomically (temp
//! file, fsync, rename, fsync of the folder). At every instant the manifest names a whole generation —
//! the previous one until the rename, the new one after. What a killed save left (a staging folder, a
//! generation no manifest names) is removed by the next save.

pub mod bin;
pub mod commands;
pub mod images;
pub mod ply;
pub mod state;

use anyhow::{Context, bail};
use bevy_ecs::resource::Resource;
use bevy_ecs::world::World;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};

pub use state::Counts;

pub const MANIFEST_FILE: &str = "manifest.json";
pub const CONTENTS_FILE: &str = "contents.json";
pub const HISTORY_FILE: &str = "history.json";
pub const MAP_FORMAT: &str = "dgsg-map";
/// The map folder's format version: a reader refuses a newer one.
pub const MAP_VERSION: u32 = 1;
/// Generations kept: the current one and the one before it.
const KEEP_GENERATIONS: usize = 2;

/// The sessions a map has seen, in order (what `manifest.json` lists).
#[derive(Resource, Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MapHistory {
    pub sessions: Vec<SessionRecord>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SessionRecord {
    /// The session's name in its recording (`mapping`, `evening`, …).
    pub name: String,
    pub mode: dgsg_components::SessionMode,
    /// The recording it came from, as given.
    pub source: String,
    pub frames: usize,
    pub complete: bool,
    /// `import` for a map made from another tool's PLY.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub origin: Option<String>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub dgsg_version: String,
    pub config_hash: String,
    /// The generation folder this manifest points to.
    pub current: String,
    /// Its ordinal (the folder is `gen-%06d`).
    pub generation: u64,
    pub sessions: Vec<SessionRecord>,
    pub counts: Counts,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Contents {
    pub format: String,
    pub files: Vec<FileEntry>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FileEntry {
    pub path: String,
    pub bytes: u64,
    pub crc32: String,
}

fn generation_name(n: u64) -> String {
    format!("gen-{n:06}")
}

fn crc_hex(bytes: &[u8]) -> String {
    format!("{:08x}", crc32fast::hash(bytes))
}

/// What a save wrote.
#[derive(Clone, Debug)]
pub struct SaveReport {
    pub generation: String,
    pub counts: Counts,
    /// Bytes on disk of the new generation and the manifest, by part; their sum is the map's size
    /// (`map.bytes`).
    pub bytes_by_part: Vec<(String, u64)>,
    pub seconds: f64,
}

impl SaveReport {
    pub fn bytes(&self) -> u64 {
        self.bytes_by_part.iter().map(|(_, b)| b).sum()
    }
}

/// The part a generation's file belongs to, for the size report.
fn part_of(path: &str) -> String {
    match path.split_once('/') {
        Some((dir, _)) => dir.to_string(),
        None => path.trim_end_matches(".json").trim_end_matches(".bin").trim_end_matches(".ply").to_string(),
    }
}

/// Whether `dir` is a map folder (it has a manifest).
pub fn is_map(dir: &Path) -> bool {
    dir.join(MANIFEST_FILE).is_file()
}

/// Reads and checks `manifest.json`.
pub fn read_manifest(dir: &Path) -> anyhow::Result<Manifest> {
    let path = dir.join(MANIFEST_FILE);
    let text = dgsg_components::textfile::read_text_file(&path, dgsg_components::textfile::MAX_DOCUMENT_BYTES)
        .with_context(|| format!("reading {}", path.display()))?;
    let value: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not valid JSON", path.display()))?;
    if value.get("format").and_then(|f| f.as_str()) != Some(MAP_FORMAT) {
        bail!(
            "{}: `format` is {}, expected \"{MAP_FORMAT}\"",
            path.display(),
            value.get("format").unwrap_or(&serde_json::Value::Null)
        );
    }
    match value.get("version").and_then(|v| v.as_u64()) {
        Some(v) if v > u64::from(MAP_VERSION) => bail!(
            "{}: map format version {v} is newer than this dgsg reads (up to {MAP_VERSION}); update dgsg",
            path.display()
        ),
        Some(_) => {}
        None => bail!("{}: `version` is missing or not a whole number", path.display()),
    }
    let manifest: Manifest = serde_json::from_value(value).with_context(|| format!("parsing {}", path.display()))?;
    if manifest.current != generation_name(manifest.generation) {
        bail!(
            "{}: `current` is {:?}, expected {:?}",
            path.display(),
            manifest.current,
            generation_name(manifest.generation)
        );
    }
    Ok(manifest)
}

/// The folder of the current generation (graph.json and instances.json live there, for `dgsg query`).
pub fn current_generation(dir: &Path) -> anyhow::Result<PathBuf> {
    Ok(dir.join(read_manifest(dir)?.current))
}

/// Reads every file of a generation, each checked against its contents list (present, the listed size,
/// the listed CRC): what `state::restore` decodes.
fn read_verified(gen_dir: &Path) -> anyhow::Result<state::Files> {
    let path = gen_dir.join(CONTENTS_FILE);
    let text = dgsg_components::textfile::read_text_file(&path, dgsg_components::textfile::MAX_DOCUMENT_BYTES)
        .with_context(|| format!("reading {}", path.display()))?;
    let contents: Contents = serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    let mut files = state::Files::new();
    for entry in contents.files {
        if !state::inside_generation(&entry.path) {
            bail!("{}: `{}` is not a path inside the generation", path.display(), entry.path);
        }
        let file = gen_dir.join(&entry.path);
        let bytes = std::fs::read(&file)
            .with_context(|| format!("reading {} (listed in {})", file.display(), path.display()))?;
        if bytes.len() as u64 != entry.bytes {
            bail!(
                "{}: {} bytes, {} lists {} (truncated or replaced)",
                file.display(),
                bytes.len(),
                CONTENTS_FILE,
                entry.bytes
            );
        }
        let crc = crc_hex(&bytes);
        if crc != entry.crc32 {
            bail!("{}: CRC-32 {crc}, {} lists {} (the file is corrupt)", file.display(), CONTENTS_FILE, entry.crc32);
        }
        files.insert(entry.path, bytes);
    }
    Ok(files)
}

/// Every file under `gen_dir` but the contents list, unchecked.
fn read_unverified(gen_dir: &Path) -> anyhow::Result<state::Files> {
    let mut files = state::Files::new();
    let mut stack = vec![gen_dir.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).with_context(|| format!("reading {}", dir.display()))? {
            let path = entry?.path();
            if path.is_dir() {
                stack.push(path);
                continue;
            }
            let name = path.strip_prefix(gen_dir).expect("under the generation").to_string_lossy().into_owned();
            if name != CONTENTS_FILE {
                let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
                files.insert(name, bytes);
            }
        }
    }
    Ok(files)
}

/// A loaded map's description.
#[derive(Clone, Debug)]
pub struct Loaded {
    pub manifest: Manifest,
    pub counts: Counts,
    pub history: MapHistory,
}

/// The configuration a map was made with (its `config.toml`).
pub fn map_config(dir: &Path) -> anyhow::Result<dgsg_components::Config> {
    let path = current_generation(dir)?.join(state::CONFIG_FILE);
    Ok(dgsg_components::Config::load(&path)?)
}

/// Loads the map in `dir` into `world` (a fresh engine's). Every file is checked before anything is
/// spawned; an error names the file and what is wrong with it.
pub fn load(world: &mut World, dir: &Path) -> anyhow::Result<Loaded> {
    if !dir.is_dir() {
        bail!("{}: no such map folder", dir.display());
    }
    let manifest = read_manifest(dir)?;
    let gen_dir = dir.join(&manifest.current);
    if !gen_dir.is_dir() {
        bail!(
            "{}: the manifest names generation {}, which is missing",
            dir.join(MANIFEST_FILE).display(),
            manifest.current
        );
    }
    let files = read_verified(&gen_dir)?;
    let (counts, history) = state::restore(world, &state::GenerationReader { dir: &gen_dir, files })?;
    world.insert_resource(history.clone());
    Ok(Loaded { manifest, counts, history })
}

/// The current generation's PLY, checked against the contents list.
pub fn verified_ply(dir: &Path) -> anyhow::Result<(PathBuf, Vec<u8>)> {
    let gen_dir = current_generation(dir)?;
    let path = gen_dir.join(ply::PLY_NAME);
    let bytes = read_verified(&gen_dir)?
        .remove(ply::PLY_NAME)
        .ok_or_else(|| anyhow::anyhow!("{}: not listed in {CONTENTS_FILE}", path.display()))?;
    Ok((path, bytes))
}

/// Spawns a generation folder into `world` without checking its files against the contents list: for the
/// fuzz tests, which hand each part's decoder damaged bytes that a CRC would otherwise stop first.
pub fn restore_unverified(world: &mut World, gen_dir: &Path) -> anyhow::Result<Counts> {
    let files = read_unverified(gen_dir)?;
    Ok(state::restore(world, &state::GenerationReader { dir: gen_dir, files })?.0)
}

fn fsync_dir(dir: &Path) -> std::io::Result<()> {
    // Directories are fsynced through a read-only handle on Unix; elsewhere this is a no-op.
    #[cfg(unix)]
    std::fs::File::open(dir)?.sync_all()?;
    let _ = dir;
    Ok(())
}

fn write_synced(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut file = std::fs::File::create(path)?;
    file.write_all(bytes)?;
    file.sync_all()
}

/// Checks that `dir` may hold a map: absent, an empty folder, or a map folder (its manifest returned).
pub fn check_map_target(dir: &Path) -> anyhow::Result<Option<Manifest>> {
    if !dir.exists() {
        return Ok(None);
    }
    if !dir.is_dir() {
        bail!("--map {}: exists and is not a folder", dir.display());
    }
    if is_map(dir) {
        return Ok(Some(read_manifest(dir)?));
    }
    let mut entries = std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))?;
    if entries.next().is_some() {
        bail!(
            "--map {}: the folder holds files but no {MANIFEST_FILE}: not a dgsg map, so nothing is written there",
            dir.display()
        );
    }
    Ok(None)
}

/// Saves the world as the next generation of the map in `dir` (created when absent).
pub fn save(world: &mut World, dir: &Path) -> anyhow::Result<SaveReport> {
    let started = std::time::Instant::now();
    let previous = check_map_target(dir)?;
    let history = world.get_resource::<MapHistory>().cloned().unwrap_or_default();
    let files = state::snapshot(world, &history)?;
    let counts = counts_of(world);
    let generation = previous.as_ref().map_or(1, |m| m.generation + 1);
    let name = generation_name(generation);
    std::fs::create_dir_all(dir).with_context(|| format!("creating the map folder {}", dir.display()))?;
    let target = dir.join(&name);
    let manifest_path = dir.join(MANIFEST_FILE);
    // What a killed save left: its staging folder beside the generation it was writing (the next save
    // writes the same generation), its temporary manifest.
    crate::atomic::clean_leftovers_logged(&target);
    crate::atomic::clean_leftovers_logged(&manifest_path);
    if target.exists() {
        // A generation no manifest names: what a save killed after its rename left. It is replaced.
        std::fs::remove_dir_all(&target).with_context(|| format!("removing the unfinished {}", target.display()))?;
    }
    let staging = crate::atomic::sibling(&target, crate::atomic::PARTIAL);
    let written = (|| -> anyhow::Result<Vec<(String, u64)>> {
        std::fs::create_dir(&staging)?;
        let mut entries = Vec::new();
        let mut dirs = std::collections::BTreeSet::new();
        for (i, (path, bytes)) in files.iter().enumerate() {
            let file = staging.join(path);
            if let Some(parent) = file.parent()
                && dirs.insert(parent.to_path_buf())
            {
                std::fs::create_dir_all(parent)?;
            }
            write_synced(&file, bytes).with_context(|| format!("writing {}", file.display()))?;
            entries.push(FileEntry { path: path.clone(), bytes: bytes.len() as u64, crc32: crc_hex(bytes) });
            if i == files.len() / 2 {
                crate::failpoint::hit("map:save_half_written");
            }
        }
        let contents = Contents { format: "dgsg-map-contents".into(), files: entries };
        // One line, as the other map documents (state.rs); only the manifest stays indented for people.
        let mut text = serde_json::to_string(&contents)?;
        text.push('\n');
        write_synced(&staging.join(CONTENTS_FILE), text.as_bytes())?;
        for d in &dirs {
            fsync_dir(d)?;
        }
        fsync_dir(&staging)?;
        crate::failpoint::hit("map:save_before_rename");
        std::fs::rename(&staging, &target)?;
        fsync_dir(dir)?;
        crate::failpoint::hit("map:save_before_manifest");
        let written = contents.files.iter().map(|e| (e.path.as_str(), e.bytes));
        Ok(sizes_by_part(written.chain([("contents", text.len() as u64)])))
    })();
    let mut bytes_by_part = match written {
        Ok(b) => b,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&staging);
            return Err(e.context(format!("saving the map into {}", dir.display())));
        }
    };
    let manifest = Manifest {
        format: MAP_FORMAT.into(),
        version: MAP_VERSION,
        dgsg_version: env!("CARGO_PKG_VERSION").into(),
        config_hash: world.resource::<dgsg_components::Config>().hash_hex(),
        current: name.clone(),
        generation,
        sessions: history.sessions.clone(),
        counts,
    };
    let mut text = serde_json::to_string_pretty(&manifest)?;
    text.push('\n');
    let tmp = crate::atomic::sibling(&manifest_path, crate::atomic::TMP);
    (|| -> std::io::Result<()> {
        write_synced(&tmp, text.as_bytes())?;
        crate::failpoint::hit("map:save_before_manifest_rename");
        std::fs::rename(&tmp, &manifest_path)?;
        fsync_dir(dir)
    })()
    .with_context(|| format!("writing {}", manifest_path.display()))?;
    crate::failpoint::hit("map:save_after_manifest");
    bytes_by_part.push(("manifest".into(), text.len() as u64));
    retire_old_generations(dir, generation);
    Ok(SaveReport { generation: name, counts, bytes_by_part, seconds: started.elapsed().as_secs_f64() })
}

/// The size the map's files would take, by part, without writing them (a run without `--map`).
pub fn snapshot_bytes(world: &mut World) -> anyhow::Result<(u64, Vec<(String, u64)>)> {
    let history = world.get_resource::<MapHistory>().cloned().unwrap_or_default();
    let files = state::snapshot(world, &history)?;
    let parts = sizes_by_part(files.iter().map(|(path, bytes)| (path.as_str(), bytes.len() as u64)));
    Ok((parts.iter().map(|(_, b)| b).sum(), parts))
}

/// Bytes summed by the part each file belongs to ([`part_of`]), in part order.
fn sizes_by_part<'a>(files: impl IntoIterator<Item = (&'a str, u64)>) -> Vec<(String, u64)> {
    let mut by_part: std::collections::BTreeMap<String, u64> = Default::default();
    for (path, bytes) in files {
        *by_part.entry(part_of(path)).or_default() += bytes;
    }
    by_part.into_iter().collect()
}

fn counts_of(world: &mut World) -> Counts {
    use dgsg_components::graph::GraphNode;
    use dgsg_components::instance::InstanceId;
    use dgsg_components::keyframe::{Keyframe, ViewArchive};
    use dgsg_components::voxel::BlockCoord;
    Counts {
        gaussians: world.resource::<dgsg_components::scene::SplatScene>().len(),
        instances: world.query::<&InstanceId>().iter(world).count(),
        nodes: world.query::<&GraphNode>().iter(world).count(),
        voxel_blocks: world.query::<&BlockCoord>().iter(world).count(),
        keyframes: world.query::<&Keyframe>().iter(world).count(),
        views: world.get_resource::<ViewArchive>().map_or(0, |a| a.0.len()),
        changes: world.get_resource::<dgsg_components::change::ChangeLog>().map_or(0, |l| l.records.len()),
    }
}

/// Removes generations older than the last [`KEEP_GENERATIONS`].
fn retire_old_generations(dir: &Path, current: u64) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        if let Some(n) = name.strip_prefix("gen-").and_then(|n| n.parse::<u64>().ok())
            && (n + KEEP_GENERATIONS as u64 <= current || n > current)
        {
            let _ = std::fs::remove_dir_all(entry.path());
        }
    }
}
