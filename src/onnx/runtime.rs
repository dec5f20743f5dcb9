//! ONNX Runtime for the whole process: one `ort` environment, created on first use from a runtime library
//! loaded at run time (`load-dynamic`), so dgsg neither links ONNX Runtime nor downloads it at build time.
//!
//! The library is the one scripts/setup.sh installs (`libonnxruntime.so.1.31.1` from the onnxruntime 1.31.1
//! wheel): a path the caller gives (a config key such as `reloc.onnx.runtime`), else the environment variable
//! `ORT_DYLIB_PATH`, which scripts/setup.sh writes to `~/.cache/dgsg/tools/env.sh`. Any ONNX model of the engine
//! (the scene-coordinate localizer, later perception) opens its session through [`session_from_file`].

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use anyhow::{Context, anyhow, bail};
use ort::environment::Environment;
use ort::session::Session;

/// The environment variable that names the library when the configuration does not.
pub const RUNTIME_ENV_VAR: &str = "ORT_DYLIB_PATH";

/// The ONNX Runtime release the `api-31` feature of `ort` is built against (older ones are refused on load).
pub const EXPECTED_RUNTIME: &str = "onnxruntime 1.31.1 (libonnxruntime.so.1.31.1)";

const SETUP_HINT: &str = "run scripts/setup.sh, which installs it into ~/.cache/dgsg/tools and writes ORT_DYLIB_PATH \
     to ~/.cache/dgsg/tools/env.sh (source that file, or set the path in the configuration)";

/// The process's environment and the library it was loaded from.
struct Runtime {
    environment: Environment,
    library: PathBuf,
}

/// One per process: ONNX Runtime allows one environment, and one library stays loaded once loaded.
static RUNTIME: OnceLock<Runtime> = OnceLock::new();
/// Serializes the first load, so that two threads do not race to load (possibly different) libraries; a failed
/// load leaves `RUNTIME` unset, and a later call may try again with another path.
static LOADING: Mutex<()> = Mutex::new(());

/// The library to load: `configured` (with the name of its config key for messages), else `ORT_DYLIB_PATH`.
fn requested_library(configured: Option<&Path>) -> anyhow::Result<(PathBuf, &'static str)> {
    if let Some(path) = configured {
        return Ok((path.to_path_buf(), "as configured"));
    }
    match std::env::var_os(RUNTIME_ENV_VAR) {
        Some(path) if !path.is_empty() => Ok((PathBuf::from(path), "from ORT_DYLIB_PATH")),
        _ => bail!(
            "no ONNX Runtime library: the configuration names none and {RUNTIME_ENV_VAR} is unset; {EXPECTED_RUNTIME} \
             is needed — {SETUP_HINT}"
        ),
    }
}

/// The process's ONNX Runtime environment, loading the library on first use from `runtime` (else
/// `ORT_DYLIB_PATH`). Once loaded, a call without a path gets the loaded one; a call naming a different file is
/// an error, since a process can hold one ONNX Runtime.
pub fn environment(runtime: Option<&Path>) -> anyhow::Result<&'static Environment> {
    if let Some(loaded) = RUNTIME.get() {
        return same_library(loaded, runtime).map(|()| &loaded.environment);
    }
    let _guard = LOADING.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some(loaded) = RUNTIME.get() {
        return same_library(loaded, runtime).map(|()| &loaded.environment);
    }
    let (library, origin) = requested_library(runtime)?;
    if !library.is_file() {
        bail!(
            "the ONNX Runtime library {} ({origin}) does not exist; {EXPECTED_RUNTIME} is needed — {SETUP_HINT}",
            library.display()
        );
    }
    let builder = ort::init_from(&library).map_err(|e| {
        anyhow!(
            "cannot load the ONNX Runtime library {} ({origin}): {e}; {EXPECTED_RUNTIME} is needed — {SETUP_HINT}",
            library.display()
        )
    })?;
    let environment = builder
        .with_name("dgsg")
        .with_telemetry(false)
        .build()
        .map_err(|e| anyhow!("ONNX Runtime from {} ({origin}) failed to start: {e}", library.display()))?;
    let loaded = RUNTIME.get_or_init(|| Runtime { environment, library });
    Ok(&loaded.environment)
}

/// Where the process's ONNX Runtime was loaded from, once it has been.
pub fn loaded_library() -> Option<&'static Path> {
    RUNTIME.get().map(|r| r.library.as_path())
}

fn same_library(loaded: &Runtime, requested: Option<&Path>) -> anyhow::Result<()> {
    let Some(requested) = requested else { return Ok(()) };
    let canonical = |p: &Path| p.canonicalize().unwrap_or_else(|_| p.to_path_buf());
    if !requested.is_file() {
        bail!("the ONNX Runtime library {} (as configured) does not exist; {SETUP_HINT}", requested.display());
    }
    if canonical(requested) != canonical(&loaded.library) {
        bail!(
            "ONNX Runtime is already loaded from {} in this process, and a process holds one: {} cannot be loaded too \
             (configure the same library for every model)",
            loaded.library.display(),
            requested.display()
        );
    }
    Ok(())
}

/// An inference session of the ONNX model in `model`, in the process's environment (see [`environment`]).
/// Errors name the model file; a missing or unloadable runtime says how to install it.
pub fn session_from_file(model: &Path, runtime: Option<&Path>) -> anyhow::Result<Session> {
    session_with_threads(model, runtime, 0)
}

/// [`session_from_file`] with `threads` intra-op threads (0: ONNX Runtime's default, one per core).
pub fn session_with_threads(model: &Path, runtime: Option<&Path>, threads: usize) -> anyhow::Result<Session> {
    if !model.is_file() {
        bail!("the ONNX model {} does not exist (or is not a file)", model.display());
    }
    let environment = environment(runtime)?;
    // ONNX Runtime's default session options (all graph optimizations, one intra-op thread per core) are what a
    // CPU inference of a fixed model wants; a thread count is for sharing the cores with the mapping.
    let mut builder = Session::builder(environment)
        .map_err(|e| anyhow!("ONNX Runtime could not start a session for {}: {e}", model.display()))?;
    // A failed run's message comes back in the error, which dgsg reports with the model and the tensor; ONNX
    // Runtime's own log line of it would only repeat it on stderr.
    builder = builder
        .with_log_level(ort::logging::LogLevel::Fatal)
        .map_err(|e| anyhow!("ONNX Runtime refused the log level for {}: {e}", model.display()))?;
    if threads > 0 {
        builder = builder
            .with_intra_threads(threads)
            .map_err(|e| anyhow!("ONNX Runtime refused {threads} intra-op threads for {}: {e}", model.display()))?;
    }
    builder
        .commit_from_file(model)
        .map_err(|e| anyhow!("{e}"))
        .with_context(|| format!("ONNX Runtime cannot load the model {}", model.display()))
}

/// The session of a configured model file: the file checked against its configured SHA-256 (`sha256`, the
/// key `sha256_key`), then loaded; errors name the config key `key` and the file.
pub fn open_model(
    path: &Path,
    key: &str,
    (sha256, sha256_key): (Option<&str>, &str),
    runtime: Option<&Path>,
    threads: usize,
) -> anyhow::Result<Session> {
    verify_checksum(path, sha256, sha256_key)?;
    session_with_threads(path, runtime, threads).with_context(|| format!("{key} = {}", path.display()))
}

/// The hex SHA-256 of a file, streamed.
pub fn sha256_of(path: &Path) -> anyhow::Result<String> {
    use sha2::Digest;
    use std::io::Read;
    let mut file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let mut hasher = sha2::Sha256::new();
    let mut buffer = vec![0u8; 1 << 20];
    loop {
        let n = file.read(&mut buffer).with_context(|| format!("reading {}", path.display()))?;
        if n == 0 {
            break;
        }
        hasher.update(&buffer[..n]);
    }
    Ok(hasher.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Checks `path` against the configured SHA-256 (`field` names the key), when one is configured.
pub fn verify_checksum(path: &Path, expected: Option<&str>, field: &str) -> anyhow::Result<()> {
    let Some(expected) = expected else { return Ok(()) };
    let actual = sha256_of(path)?;
    if !actual.eq_ignore_ascii_case(expected) {
        bail!(
            "{}: SHA-256 is {actual}, but {field} = {expected}: not the file the configuration expects",
            path.display()
        );
    }
    Ok(())
}
