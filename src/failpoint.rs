//! Named points at which a test can make the process die the way a kill would: `DGSG_FAILPOINT=<name>`
//! aborts there (no destructors, no cleanup, no flush), so the kill tests can stop a run in the exact
//! windows that timed kills only hit by chance. Unset (always, outside tests), a point costs one load.

use std::sync::OnceLock;

/// The environment variable naming the point to die at.
pub const ENV: &str = "DGSG_FAILPOINT";

/// Aborts the process when `DGSG_FAILPOINT` names `point`.
pub fn hit(point: &str) {
    static CHOSEN: OnceLock<Option<String>> = OnceLock::new();
    let chosen = CHOSEN.get_or_init(|| std::env::var(ENV).ok().filter(|v| !v.is_empty()));
    if chosen.as_deref() == Some(point) {
        eprintln!("{ENV}={point}: aborting here");
        std::process::abort();
    }
}
