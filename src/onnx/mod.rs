//! ONNX models run through ONNX Runtime (`ort`, the library loaded at run time): the process's runtime
//! ([`runtime`]), the scene-coordinate coarse localizer of `reloc.localizer = "onnx"` ([`localizer`]) and the
//! open-vocabulary perception of `perception.backend = "onnx"` ([`perception`]: [`detector`], [`segmenter`],
//! [`clip`] with its [`tokenizer`]); [`check`] is `dgsg models check`.

pub mod check;
pub mod clip;
pub mod detector;
pub mod image_ops;
pub mod localizer;
pub mod perception;
pub mod runtime;
pub mod segmenter;
pub mod tensors;
pub mod tokenizer;

pub use localizer::{OnnxLocalizer, onnx_localizer};
pub use perception::{OnnxModels, OnnxPerception, install_perception};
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
