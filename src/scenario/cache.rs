//! Generated sequences cached by the content of their scenario file, so `dgsg run scenario.toml` renders
//! a scenario once and replays it afterwards.
//!
//! Location: `$DGSG_CACHE/scenarios/`, else `$XDG_CACHE_HOME/dgsg/scenarios/`, else
//! `~/.cache/dgsg/scenarios/`; one folder `<file stem>-<hash>` per content. A folder is generated under a
//! staging name and renamed into place when complete, so an interrupted run never leaves a half cache; two
//! runs racing on the same scenario both produce the same bytes, and the loser discards its copy.

use anyhow::Context;
use std::path::{Path, PathBuf};

use super::GENERATOR_REVISION;
use super::rng::{fnv1a, mix};

/// The cache's root folder (without the `scenarios/` level).
pub fn cache_root() -> PathBuf {
    let var = |name: &str| std::env::var_os(name).filter(|v| !v.is_empty()).map(PathBuf::from);
    if let Some(dir) = var("DGSG_CACHE") {
        return dir;
    }
    if let Some(dir) = var("XDG_CACHE_HOME") {
        return dir.join("dgsg");
    }
    if let Some(home) = var("HOME") {
        return home.join(".cache").join("dgsg");
    }
    std::env::temp_dir().join("dgsg-cache")
}

/// The cache key of a scenario text: its bytes, the generator revision and the crate version.
pub fn content_hash(text: &str) -> String {
    let h = mix(&[fnv1a(text.as_bytes()), u64::from(GENERATOR_REVISION), fnv1a(env!("CARGO_PKG_VERSION").as_bytes())]);
    format!("{h:016x}")
}

/// The generated sequence of `toml_path`, generating it into the default cache first when needed.
pub fn ensure_generated(toml_path: &Path) -> anyhow::Result<PathBuf> {
    ensure_generated_in(toml_path, &cache_root().join("scenarios"))
}

/// As [`ensure_generated`], with the cache in `root`.
pub fn ensure_generated_in(toml_path: &Path, root: &Path) -> anyhow::Result<PathBuf> {
    // Bounded and regular files only: a FIFO or a device named like a scenario must not block or read forever.
    let text = dgsg_components::textfile::read_text_file(toml_path, dgsg_components::textfile::MAX_SETTINGS_BYTES)
        .with_context(|| format!("reading scenario {}", toml_path.display()))?;
    let stem: String = toml_path
        .file_stem()
        .map(|s| {
            s.to_string_lossy()
                .chars()
                .map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' })
                .collect()
        })
        .unwrap_or_else(|| "scenario".into());
    let dir = root.join(format!("{stem}-{}", content_hash(&text)));
    // What a generation killed half-way left (its staging folder) goes first.
    crate::atomic::clean_leftovers_logged(&dir);
    if dir.join(crate::sequence::MANIFEST).is_file() {
        // A cache folder can be damaged after the fact (a disk filled up, a file deleted by hand): check it
        // opens and holds every frame before replaying it, and make it again when it does not.
        match crate::sources::native::check_complete(&dir) {
            Ok(()) => {
                tracing::info!("scenario {} is cached in {}", toml_path.display(), dir.display());
                return Ok(dir);
            }
            Err(damage) => {
                tracing::warn!("the cached scenario {} is damaged ({damage}); generating it again", dir.display());
                let scenario = super::from_toml_str(&text, &toml_path.display().to_string())?;
                // Into a staging folder that replaces the damaged one only when complete.
                super::write::replace_with_generated(&scenario, &dir, Some(&text), true)?;
                return Ok(dir);
            }
        }
    }
    let scenario = super::from_toml_str(&text, &toml_path.display().to_string())?;
    std::fs::create_dir_all(root).with_context(|| format!("creating the scenario cache {}", root.display()))?;
    tracing::info!("generating scenario {} into {}", toml_path.display(), dir.display());
    let staging = crate::atomic::sibling(&dir, crate::atomic::PARTIAL);
    if let Err(e) = super::write::write_into(&scenario, &staging, Some(&text), true) {
        let _ = std::fs::remove_dir_all(&staging);
        return Err(e.into());
    }
    if let Err(e) = std::fs::rename(&staging, &dir) {
        let _ = std::fs::remove_dir_all(&staging);
        // Another run finished the same content first; its folder is as good as ours.
        if dir.join(crate::sequence::MANIFEST).is_file() {
            return Ok(dir);
        }
        return Err(e).with_context(|| format!("moving the generated scenario into {}", dir.display()));
    }
    Ok(dir)
}
