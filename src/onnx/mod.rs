//! ONNX models run through ONNX Runtime (`ort`, the library loaded at run time): the process's runtime
//! ([`runtime`]) and the scene-coordinate coarse localizer of `reloc.localizer = "onnx"` ([`localizer`]).

pub mod localizer;
pub mod runtime;

pub use localizer::{OnnxLocalizer, onnx_localizer};
pub use runtime::session_from_file;

/// Inserts the `onnx` coarse localizer when the configuration asks for it (`reloc.localizer = "onnx"`); the
/// other localizers are the engine's own.
pub fn install_localizer(engine: &mut crate::engine::Engine) -> anyhow::Result<()> {
    let config = engine.config().reloc.clone();
    if config.localizer != dgsg_components::config::LocalizerKind::Onnx {
        return Ok(());
    }
    let localizer = onnx_localizer(&config.onnx)?;
    engine.insert_resource(dgsg_components::reloc::CoarseLocalizerBackend(localizer));
    Ok(())
}
