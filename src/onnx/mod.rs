//! ONNX models run through ONNX Runtime (`ort`, the library loaded at run time): the process's runtime
//! ([`runtime`]) and the scene-coordinate coarse localizer of `reloc.localizer = "onnx"` ([`localizer`]).

pub mod localizer;
pub mod runtime;

pub use localizer::{OnnxLocalizer, onnx_localizer};
pub use runtime::session_from_file;
