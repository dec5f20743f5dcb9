//! Outputs that are either the old one or the new one, whole, whatever happens to the process.
//!
//! - A file is written to a temporary sibling, flushed, then renamed over the target ([`write_atomic`]).
//! - A folder (a generated sequence, a run's outputs) is built under a staging sibling and swapped with
//!   the target in one step ([`replace_dir`]): Linux's `renameat2(RENAME_EXCHANGE)` exchanges the two
//!   names atomically; elsewhere (or on a file system without it) two renames are used, and the one
//!   window between them is repaired by [`clean_leftovers`] on the next start.
//!
//! Every temporary name is `.<target name>.<tag>-<pid>-<nanos>` beside the target, with tag `partial`
//! (being written), `old` (the previous version, being retired) or `tmp` (a file being written). A
//! leftover whose process is gone is what a killed run left; [`clean_leftovers`] removes it, or restores
//! it when it is the only whole copy.

use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Tags of temporary siblings.
pub const PARTIAL: &str = "partial";
pub const OLD: &str = "old";
pub const TMP: &str = "tmp";

/// A sibling of `target` for staging or retiring, unique to this process and moment.
pub fn sibling(target: &Path, tag: &str) -> PathBuf {
    let name = target.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "output".into());
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    target.with_file_name(format!(".{name}.{tag}-{}-{nanos}", std::process::id()))
}

pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)?;
    }
    let tmp = sibling(path, TMP);
    let result = (|| {
        let mut file = std::fs::File::create(&tmp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

pub fn write_json_atomic<T: Serialize>(path: &Path, value: &T) -> std::io::Result<()> {
    let mut text = serde_json::to_string_pretty(value).map_err(std::io::Error::other)?;
    text.push('\n');
    write_atomic(path, text.as_bytes())
}

/// How [`replace_dir`] put the new folder in place.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Swap {
    /// The target did not exist: one rename.
    Renamed,
    /// One atomic exchange of the two names.
    Exchanged,
    /// Two renames (no atomic exchange here); a kill between them is repaired by [`clean_leftovers`].
    TwoRenames,
}

/// Puts the folder `staging` at `target`, replacing what is there, and removes the previous version.
/// At every instant `target` is the old folder or the new one (with the exchange), or, in the two-rename
/// fallback, absent for one rename's time while the old one waits under an `old` sibling.
pub fn replace_dir(staging: &Path, target: &Path) -> std::io::Result<Swap> {
    if std::fs::symlink_metadata(target).is_err() {
        std::fs::rename(staging, target)?;
        return Ok(Swap::Renamed);
    }
    if exchange(staging, target)? {
        // `staging` now names the previous version.
        crate::failpoint::hit("replace_dir:exchanged");
        std::fs::remove_dir_all(staging)?;
        return Ok(Swap::Exchanged);
    }
    replace_with_two_renames(staging, target)?;
    Ok(Swap::TwoRenames)
}

/// The fallback of [`replace_dir`]: retire the target under an `old` sibling, rename the staging folder in,
/// then remove the retired one.
pub fn replace_with_two_renames(staging: &Path, target: &Path) -> std::io::Result<()> {
    let retired = sibling(target, OLD);
    std::fs::rename(target, &retired)?;
    crate::failpoint::hit("replace_dir:retired");
    if let Err(e) = std::fs::rename(staging, target) {
        // Put the previous version back rather than leave nothing.
        let _ = std::fs::rename(&retired, target);
        return Err(e);
    }
    std::fs::remove_dir_all(&retired)
}

/// Exchanges the names `a` and `b` atomically. `Ok(false)` when this system or file system cannot.
#[cfg(target_os = "linux")]
fn exchange(a: &Path, b: &Path) -> std::io::Result<bool> {
    use std::ffi::CString;
    use std::os::unix::ffi::OsStrExt;
    let (ca, cb) = (CString::new(a.as_os_str().as_bytes())?, CString::new(b.as_os_str().as_bytes())?);
    // SAFETY: both are valid NUL-terminated paths; renameat2 reads them and touches no other memory.
    let rc =
        unsafe { libc::renameat2(libc::AT_FDCWD, ca.as_ptr(), libc::AT_FDCWD, cb.as_ptr(), libc::RENAME_EXCHANGE) };
    if rc == 0 {
        return Ok(true);
    }
    let error = std::io::Error::last_os_error();
    match error.raw_os_error() {
        // No renameat2 (old kernel or libc), or a file system that does not support the flag.
        Some(libc::ENOSYS) | Some(libc::EINVAL) | Some(libc::ENOTSUP) => Ok(false),
        _ => Err(error),
    }
}

#[cfg(not(target_os = "linux"))]
fn exchange(_a: &Path, _b: &Path) -> std::io::Result<bool> {
    Ok(false)
}

/// A temporary sibling of some target, parsed from its name.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Leftover {
    pub path: PathBuf,
    pub tag: String,
    pub pid: u32,
    pub nanos: u128,
}

/// The temporary siblings of `target` (any tag), whether or not their process still runs.
pub fn leftovers_of(target: &Path) -> Vec<Leftover> {
    let Some(name) = target.file_name().map(|n| n.to_string_lossy().into_owned()) else { return Vec::new() };
    let parent = match target.parent().filter(|p| !p.as_os_str().is_empty()) {
        Some(p) => p.to_path_buf(),
        None => PathBuf::from("."),
    };
    let prefix = format!(".{name}.");
    let Ok(entries) = std::fs::read_dir(&parent) else { return Vec::new() };
    let mut found = Vec::new();
    for entry in entries.flatten() {
        let file_name = entry.file_name().to_string_lossy().into_owned();
        let Some(rest) = file_name.strip_prefix(&prefix) else { continue };
        let Some((tag, stamp)) = rest.split_once('-') else { continue };
        let Some((pid, nanos)) = stamp.split_once('-') else { continue };
        let (Ok(pid), Ok(nanos)) = (pid.parse::<u32>(), nanos.parse::<u128>()) else { continue };
        if [PARTIAL, OLD, TMP].contains(&tag) {
            found.push(Leftover { path: entry.path(), tag: tag.to_string(), pid, nanos });
        }
    }
    found.sort_by_key(|l| l.nanos);
    found
}

/// Whether process `pid` runs (on Unix; elsewhere every process is assumed alive, so nothing that might
/// be in use is removed).
pub fn process_alive(pid: u32) -> bool {
    #[cfg(unix)]
    {
        if pid == std::process::id() {
            return true;
        }
        let Ok(pid) = libc::pid_t::try_from(pid) else { return false };
        // SAFETY: signal 0 only checks that the process exists and may be signalled.
        let rc = unsafe { libc::kill(pid, 0) };
        rc == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
    }
    #[cfg(not(unix))]
    {
        let _ = pid;
        true
    }
}

/// What [`clean_leftovers`] did.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Cleaned {
    pub removed: Vec<PathBuf>,
    /// An `old` sibling put back at the target, which a kill between the two renames had left absent.
    pub restored: Option<PathBuf>,
}

/// Removes what killed processes left beside `target` (staging folders, retired versions, temporary
/// files), and, when the target is missing but a retired version of it survives, puts the newest one back:
/// a kill between the two renames of the fallback swap leaves exactly that. Leftovers of running
/// processes are not touched.
pub fn clean_leftovers(target: &Path) -> std::io::Result<Cleaned> {
    let dead: Vec<Leftover> = leftovers_of(target).into_iter().filter(|l| !process_alive(l.pid)).collect();
    let mut cleaned = Cleaned::default();
    if std::fs::symlink_metadata(target).is_err()
        && let Some(newest_old) = dead.iter().filter(|l| l.tag == OLD).max_by_key(|l| l.nanos)
    {
        std::fs::rename(&newest_old.path, target)?;
        cleaned.restored = Some(newest_old.path.clone());
    }
    for leftover in dead {
        if cleaned.restored.as_ref() == Some(&leftover.path) {
            continue;
        }
        let meta = match std::fs::symlink_metadata(&leftover.path) {
            Ok(m) => m,
            Err(_) => continue, // removed meanwhile
        };
        if meta.is_dir() {
            std::fs::remove_dir_all(&leftover.path)?;
        } else {
            std::fs::remove_file(&leftover.path)?;
        }
        cleaned.removed.push(leftover.path);
    }
    Ok(cleaned)
}

/// [`clean_leftovers`] with what it did logged; a failure is a warning (the leftovers only take space).
pub fn clean_leftovers_logged(target: &Path) {
    match clean_leftovers(target) {
        Ok(cleaned) => {
            if let Some(old) = &cleaned.restored {
                tracing::warn!(
                    "{} was missing after an interrupted replacement; restored the previous version from {}",
                    target.display(),
                    old.display()
                );
            }
            for path in &cleaned.removed {
                tracing::info!("removed {}, left by an interrupted run", path.display());
            }
        }
        Err(e) => tracing::warn!("could not clean what an interrupted run left beside {}: {e}", target.display()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) {
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join(name), text).unwrap();
    }

    fn read(dir: &Path, name: &str) -> String {
        std::fs::read_to_string(dir.join(name)).unwrap()
    }

    /// A name like the ones `sibling` makes, for a process that is certainly gone (pids are below 2²²
    /// on Linux).
    fn dead_sibling(target: &Path, tag: &str, nanos: u128) -> PathBuf {
        let name = target.file_name().unwrap().to_string_lossy();
        target.with_file_name(format!(".{name}.{tag}-4294967294-{nanos}"))
    }

    #[test]
    fn replace_dir_swaps_the_whole_folder() {
        let root = tempfile::tempdir().unwrap();
        let target = root.path().join("out");
        write(&target, "a.json", "old");
        write(&target, "stale.png", "old");
        let staging = sibling(&target, PARTIAL);
        write(&staging, "a.json", "new");
        let swap = replace_dir(&staging, &target).unwrap();
        assert!(matches!(swap, Swap::Exchanged | Swap::TwoRenames));
        assert_eq!(read(&target, "a.json"), "new");
        assert!(!target.join("stale.png").exists(), "the previous version's files go with it");
        assert!(leftovers_of(&target).is_empty());
        // No target yet: a plain rename.
        let fresh = root.path().join("fresh");
        let staging = sibling(&fresh, PARTIAL);
        write(&staging, "a.json", "new");
        assert_eq!(replace_dir(&staging, &fresh).unwrap(), Swap::Renamed);
        assert_eq!(read(&fresh, "a.json"), "new");
    }

    #[test]
    fn the_two_rename_fallback_replaces_too() {
        let root = tempfile::tempdir().unwrap();
        let target = root.path().join("out");
        write(&target, "a.json", "old");
        let staging = sibling(&target, PARTIAL);
        write(&staging, "a.json", "new");
        replace_with_two_renames(&staging, &target).unwrap();
        assert_eq!(read(&target, "a.json"), "new");
        assert!(leftovers_of(&target).is_empty());
    }

    #[test]
    fn a_kill_between_the_two_renames_is_repaired_on_the_next_start() {
        let root = tempfile::tempdir().unwrap();
        let target = root.path().join("out");
        // What a process killed after its first rename leaves: the old folder retired, the new one staged.
        write(&dead_sibling(&target, OLD, 10), "a.json", "old");
        write(&dead_sibling(&target, PARTIAL, 5), "a.json", "new, never swapped in");
        let cleaned = clean_leftovers(&target).unwrap();
        assert!(cleaned.restored.is_some());
        assert_eq!(read(&target, "a.json"), "old");
        assert_eq!(cleaned.removed.len(), 1);
        assert!(leftovers_of(&target).is_empty());
    }

    #[test]
    fn leftovers_of_running_processes_and_other_files_are_kept() {
        let root = tempfile::tempdir().unwrap();
        let target = root.path().join("out");
        write(&target, "a.json", "current");
        let mine = sibling(&target, PARTIAL);
        write(&mine, "a.json", "being written by this process");
        let dead_tmp = dead_sibling(&target, TMP, 1);
        std::fs::write(&dead_tmp, "half a file").unwrap();
        write(root.path(), ".out.notes", "a user's file that merely looks similar");
        write(root.path(), ".out.old-abc-1", "not a pid");
        let cleaned = clean_leftovers(&target).unwrap();
        assert_eq!(cleaned.removed, vec![dead_tmp]);
        assert!(cleaned.restored.is_none(), "the target exists: nothing to restore");
        assert!(mine.exists());
        assert!(root.path().join(".out.notes").exists() && root.path().join(".out.old-abc-1").exists());
    }

    #[test]
    fn write_atomic_leaves_no_temporary_file() {
        let root = tempfile::tempdir().unwrap();
        let path = root.path().join("sub").join("run.json");
        write_atomic(&path, b"{}").unwrap();
        write_atomic(&path, b"{\"a\": 1}").unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "{\"a\": 1}");
        assert!(leftovers_of(&path).is_empty());
    }
}
