//! A run's output folder (`dgsg run --out DIR`) as one unit: checked and created before the replay, written
//! into a staging sibling, and swapped with the previous folder in one step when the run ends
//! ([`crate::atomic::replace_dir`]). A killed run leaves the previous folder as it was; a finished or
//! failed one replaces it whole (run.json says whether it is complete), so no file of one run ever sits
//! beside a file of another, and nothing of an earlier run (a stale `renders/`) survives.

use anyhow::{Context, bail};
use std::path::{Component, Path, PathBuf};

use crate::atomic;

/// `run.json`'s `format`.
pub const RUN_FORMAT: &str = "dgsg-run";
pub const RUN_FILE: &str = "run.json";
pub const METRICS_FILE: &str = "metrics.json";
pub const RENDERS_DIR: &str = "renders";
/// Every revisit frame's poses, errors and times (written when a run relocalized frames).
pub const RELOC_FILE: &str = "reloc.json";
/// The changes applied to the map by revisits, and every consistency check (written after a revisit).
pub const CHANGES_FILE: &str = "changes.json";
/// What a run folder holds besides Rerun recordings a run saved into it.
pub const RUN_ENTRIES: [&str; 8] = [
    RUN_FILE,
    METRICS_FILE,
    crate::graph::GRAPH_FILE,
    crate::grounding::INSTANCES_FILE,
    crate::grounding::GROUNDING_FILE,
    RENDERS_DIR,
    RELOC_FILE,
    CHANGES_FILE,
];

/// A run's outputs, staged until [`RunOutputs::commit`].
#[derive(Debug)]
pub struct RunOutputs {
    target: PathBuf,
    staging: PathBuf,
    committed: bool,
}

impl RunOutputs {
    /// Checks that `target` may receive a run's outputs (absent, an empty folder, or the folder of an
    /// earlier run), cleans what killed runs left beside it, and creates the staging folder, so a bad
    /// `--out` fails before the replay rather than after it.
    pub fn prepare(target: &Path) -> anyhow::Result<Self> {
        check_replaceable(target)?;
        atomic::clean_leftovers_logged(target);
        check_replaceable(target)?;
        if let Some(parent) = target.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).with_context(|| {
                format!("--out {}: cannot create the folder {}", target.display(), parent.display())
            })?;
        }
        let staging = atomic::sibling(target, atomic::PARTIAL);
        std::fs::create_dir(&staging).with_context(|| {
            format!("--out {}: cannot write beside it ({} could not be created)", target.display(), staging.display())
        })?;
        Ok(Self { target: target.to_path_buf(), staging, committed: false })
    }

    /// The folder the outputs are written into until the commit.
    pub fn dir(&self) -> &Path {
        &self.staging
    }

    pub fn target(&self) -> &Path {
        &self.target
    }

    /// Where a file the user named at `path` is written when it lies inside the output folder (it becomes
    /// part of the unit); `None` when it lies outside.
    pub fn staged_path(&self, path: &Path) -> Option<PathBuf> {
        let inside = lexical_absolute(path)?.strip_prefix(lexical_absolute(&self.target)?).ok()?.to_path_buf();
        (!inside.as_os_str().is_empty()).then(|| self.staging.join(inside))
    }

    /// Swaps the staged folder in place of the target.
    pub fn commit(mut self) -> anyhow::Result<()> {
        crate::failpoint::hit("outputs:before_commit");
        atomic::replace_dir(&self.staging, &self.target).with_context(|| {
            format!("moving the outputs from {} into {}", self.staging.display(), self.target.display())
        })?;
        self.committed = true;
        Ok(())
    }
}

impl Drop for RunOutputs {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.staging);
        }
    }
}

/// Where the recording of a run that failed is kept, beside the one a finished run would have replaced:
/// `lr.rrd` → `lr.incomplete.rrd`.
pub fn incomplete_recording_path(path: &Path) -> PathBuf {
    let stem = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "recording".into());
    let name = match path.extension() {
        Some(ext) => format!("{stem}.incomplete.{}", ext.to_string_lossy()),
        None => format!("{stem}.incomplete"),
    };
    path.with_file_name(name)
}

/// Refuses a target that is a file, or a folder that holds anything but an earlier run's outputs.
fn check_replaceable(target: &Path) -> anyhow::Result<()> {
    let meta = match std::fs::symlink_metadata(target) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => bail!("--out {}: {e}", target.display()),
    };
    if !meta.is_dir() {
        bail!("--out {}: exists and is not a folder; give a folder for the run's outputs", target.display());
    }
    let entries: Vec<String> = std::fs::read_dir(target)
        .with_context(|| format!("--out {}: cannot list it", target.display()))?
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    if entries.is_empty() {
        return Ok(());
    }
    let foreign: Vec<&String> =
        entries.iter().filter(|name| !RUN_ENTRIES.contains(&name.as_str()) && !name.ends_with(".rrd")).collect();
    let run_json = target.join(RUN_FILE);
    let is_run = entries.iter().any(|e| e == RUN_FILE) && looks_like_run_json(&run_json);
    if !is_run || !foreign.is_empty() {
        let shown: Vec<&str> = foreign.iter().take(3).map(|s| s.as_str()).collect();
        let what = if is_run {
            format!(
                "holds files that are no run output ({}{})",
                shown.join(", "),
                if foreign.len() > 3 { ", …" } else { "" }
            )
        } else {
            "is not empty and is not the output folder of an earlier dgsg run (it has no dgsg run.json)".to_string()
        };
        bail!(
            "--out {}: {what}; the folder is replaced as a whole when the run ends, so choose a new or empty folder",
            target.display()
        );
    }
    Ok(())
}

/// An earlier run's `run.json`: this format, or the one before `format` was written (it had
/// `dgsg_version` and `config_hash`).
fn looks_like_run_json(path: &Path) -> bool {
    let Ok(text) = dgsg_components::textfile::read_text_file(path, dgsg_components::textfile::MAX_SETTINGS_BYTES)
    else {
        return false;
    };
    let Ok(serde_json::Value::Object(map)) = serde_json::from_str::<serde_json::Value>(&text) else { return false };
    map.get("format").and_then(|f| f.as_str()) == Some(RUN_FORMAT)
        || (map.contains_key("dgsg_version") && map.contains_key("config_hash"))
}

/// `path` made absolute against the working folder, with `.` and `..` resolved by name (the paths compared
/// need not exist yet).
fn lexical_absolute(path: &Path) -> Option<PathBuf> {
    let absolute = std::path::absolute(path).ok()?;
    let mut out = PathBuf::new();
    for component in absolute.components() {
        match component {
            Component::ParentDir => {
                out.pop();
            }
            Component::CurDir => {}
            other => out.push(other),
        }
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refuses_files_and_foreign_folders_before_anything_is_written() {
        let root = tempfile::tempdir().unwrap();
        let file = root.path().join("notes.txt");
        std::fs::write(&file, "keep").unwrap();
        let e = RunOutputs::prepare(&file).unwrap_err().to_string();
        assert!(e.contains("not a folder"), "{e}");
        let foreign = root.path().join("mine");
        std::fs::create_dir(&foreign).unwrap();
        std::fs::write(foreign.join("important.txt"), "keep").unwrap();
        let e = RunOutputs::prepare(&foreign).unwrap_err().to_string();
        assert!(e.contains("not the output folder of an earlier dgsg run"), "{e}");
        std::fs::write(foreign.join(RUN_FILE), format!("{{\"format\": \"{RUN_FORMAT}\"}}")).unwrap();
        let e = RunOutputs::prepare(&foreign).unwrap_err().to_string();
        assert!(e.contains("important.txt"), "{e}");
        assert_eq!(std::fs::read_to_string(foreign.join("important.txt")).unwrap(), "keep");
        assert_eq!(atomic::leftovers_of(&foreign).len(), 0, "no staging folder was made");
    }

    #[test]
    fn an_uncommitted_run_leaves_the_previous_outputs_and_no_staging() {
        let root = tempfile::tempdir().unwrap();
        let target = root.path().join("out");
        std::fs::create_dir(&target).unwrap();
        std::fs::write(target.join(RUN_FILE), format!("{{\"format\": \"{RUN_FORMAT}\", \"old\": true}}")).unwrap();
        {
            let outputs = RunOutputs::prepare(&target).unwrap();
            std::fs::write(outputs.dir().join(RUN_FILE), "{}").unwrap();
        }
        assert!(std::fs::read_to_string(target.join(RUN_FILE)).unwrap().contains("old"));
        assert!(atomic::leftovers_of(&target).is_empty());
        let outputs = RunOutputs::prepare(&target).unwrap();
        std::fs::write(outputs.dir().join(RUN_FILE), "{\"new\": true}").unwrap();
        outputs.commit().unwrap();
        assert!(std::fs::read_to_string(target.join(RUN_FILE)).unwrap().contains("new"));
    }

    #[test]
    fn paths_inside_the_output_folder_are_staged() {
        let root = tempfile::tempdir().unwrap();
        let target = root.path().join("out");
        let outputs = RunOutputs::prepare(&target).unwrap();
        let inside = outputs.staged_path(&root.path().join("out/./sub/../rec.rrd")).unwrap();
        assert_eq!(inside, outputs.dir().join("rec.rrd"));
        assert!(outputs.staged_path(&root.path().join("rec.rrd")).is_none());
        assert!(outputs.staged_path(&root.path().join("out2/rec.rrd")).is_none());
    }
}
