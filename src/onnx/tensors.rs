//! What every ONNX model's loader checks and says about its tensors: a tensor's type as messages show it,
//! finding inputs and outputs by name, and the rank-and-dtype checks of the model contracts (docs/MODELS.md,
//! docs/ACE.md).

use ort::session::Session;
use ort::value::{Outlet, TensorElementType, ValueType};

/// `float32 [1, 4, height_over_8, width_over_8]`: a tensor's type as error messages show it.
pub fn describe(dtype: &ValueType) -> String {
    match dtype {
        ValueType::Tensor { ty, shape, dimension_symbols } => {
            let ty = element_name(*ty);
            let dims: Vec<String> = shape
                .iter()
                .enumerate()
                .map(|(i, &d)| match (d, dimension_symbols.get(i)) {
                    (-1, Some(symbol)) if !symbol.is_empty() => symbol.clone(),
                    (-1, _) => "?".to_string(),
                    (d, _) => d.to_string(),
                })
                .collect();
            format!("{ty} [{}]", dims.join(", "))
        }
        other => format!("{other}"),
    }
}

fn element_name(ty: TensorElementType) -> String {
    match ty {
        TensorElementType::Float32 => "float32".into(),
        TensorElementType::Int64 => "int64".into(),
        TensorElementType::Int32 => "int32".into(),
        other => other.to_string(),
    }
}

/// One tensor of a model as `dgsg models check` lists it.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct TensorInfo {
    pub name: String,
    /// `float32 [1, 3, 640, 640]`; dynamic dims by their symbol or `?`.
    pub kind: String,
}

/// The model's inputs and outputs, in order.
pub fn signature(session: &Session) -> (Vec<TensorInfo>, Vec<TensorInfo>) {
    let list = |outlets: &[Outlet]| {
        outlets.iter().map(|o| TensorInfo { name: o.name().to_string(), kind: describe(o.dtype()) }).collect()
    };
    (list(session.inputs()), list(session.outputs()))
}

/// The dims of a tensor of element type `ty` and rank `rank` (−1 where dynamic), else `None`.
pub fn dims_of(outlet: &Outlet, ty: TensorElementType, rank: usize) -> Option<Vec<i64>> {
    match outlet.dtype() {
        ValueType::Tensor { ty: t, shape, .. } if *t == ty && shape.len() == rank => Some(shape.to_vec()),
        _ => None,
    }
}

/// The element type of a tensor outlet.
pub fn element_type(outlet: &Outlet) -> Option<TensorElementType> {
    match outlet.dtype() {
        ValueType::Tensor { ty, .. } => Some(*ty),
        _ => None,
    }
}

/// A dim that is fixed to a positive size.
pub fn fixed(d: i64) -> Option<usize> {
    usize::try_from(d).ok().filter(|&d| d >= 1)
}

/// Whether a dim admits `n`: fixed to it, or dynamic.
pub fn admits(d: i64, n: usize) -> bool {
    d == -1 || fixed(d) == Some(n)
}

/// The input named `name`.
pub fn input_named<'s>(session: &'s Session, name: &str) -> Option<&'s Outlet> {
    session.inputs().iter().find(|o| o.name() == name)
}

/// The output named `name`.
pub fn output_named<'s>(session: &'s Session, name: &str) -> Option<&'s Outlet> {
    session.outputs().iter().find(|o| o.name() == name)
}

/// `a, b, c`: the names of outlets, for messages.
pub fn names(outlets: &[Outlet]) -> String {
    outlets.iter().map(|o| format!("`{}`", o.name())).collect::<Vec<_>>().join(", ")
}
