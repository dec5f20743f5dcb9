//! The wgpu backend of dgsg's differentiable Gaussian rasterizer ([`GpuSplat`]).
//!
//! One WGSL kernel per stage in this crate's folder (`shaders/`), named after the stage, with the CPU
//! reference's boundaries and formulas (`dgsg_systems::splat`): `project`, the radix sort (`sort_count`,
//! `sort_scatter`) over the prefix sum (`scan_blocks`, `scan_add`), `tile_counts`, `tile_keys`,
//! `tile_ranges`, `rasterize`; backward `rasterize_backward`, `project_backward`, `pose_reduce`; the optimizer
//! `adam`, on moments kept on the device ([`dgsg_components::splat::DeviceAdam`]). `prelude.wgsl` holds what
//! every kernel shares (the scene row, the finiteness tests, the multi-pass uniform), `common.wgsl` what the
//! rasterizer's kernels share (the uniforms, the splat record, the exponential, the EWA terms), and a header
//! generated from the Rust constants is prepended to every kernel.
//!
//! Decisions that hold throughout:
//! - no float atomics (WGSL has none, and they would make results depend on scheduling): each tile writes
//!   its own slots of the per-intersection gradient buffer and each Gaussian sums its own, as on the CPU,
//!   so the backend is deterministic;
//! - sorts are stable radix sorts, so depth ties break by candidate order exactly as on the CPU;
//! - NaN / Inf / zero-quaternion inputs are culled by bit tests (WGSL may assume floats are finite);
//! - the pose gradient's final sum is in f64 on the host, as on the CPU.

pub mod backend;
pub mod context;
pub mod gpu;
pub mod kernels;
pub mod sort;

pub use backend::{GpuForward, GpuSplat, StageOutputs, StageSplat};
pub use context::{AdapterChoice, ContextError, GpuContext};
