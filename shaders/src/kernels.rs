//! The compute pipelines: each kernel's WGSL file (../*.wgsl) with the generated constants header, and the
//! shared rasterizer helpers (common.wgsl) for the kernels that use them.

use dgsg_components::gaussian::SH_C0;
use dgsg_components::splat::{NO_GAUSSIAN, TILE_SIZE};
use dgsg_systems::splat::project::MIN_QUAT_NORM;
use dgsg_systems::splat::rasterize_backward::IsectGrad;

/// Invocations per 1D workgroup, and the block size of the scans and the radix sort.
pub const BLOCK: u32 = 256;
/// Bits per radix-sort digit: 16 buckets keep each block's histogram and scatter cheap in workgroup memory.
pub const RADIX_BITS: u32 = 4;
/// Pixels of a tile row each invocation of the forward tile kernel blends (64 invocations per tile).
pub const PIXELS_PER_INVOCATION: u32 = 4;
/// Splats the forward tile kernel gathers into workgroup memory at a time: one per invocation, 64 × 64 bytes
/// = 4 KiB of the 16 KiB of workgroup memory WebGPU guarantees.
pub const RASTER_BATCH: u32 = 64;
/// Gaussians the backward tile kernel walks between two reductions: one per invocation (a tile row), so the
/// 16 × 16 rows × 10 sums (10 KiB) and the chunk's splats (1 KiB) fit in WebGPU's 16 KiB of workgroup memory.
pub const BACKWARD_CHUNK: u32 = TILE_SIZE;
/// Floats per intersection gradient, the CPU's `IsectGrad`.
pub const ISECT_GRAD_WIDTH: u32 = (size_of::<IsectGrad>() / size_of::<f32>()) as u32;
pub const FLAG_PARAM_GRADS: u32 = 1;
pub const FLAG_ALPHA_TERMS: u32 = 2;
/// The Adam kernel's flags: the loss's own log-scale gradients are given; some rows are frozen.
pub const ADAM_SCALE_GRADS: u32 = 1;
pub const ADAM_FROZEN: u32 = 2;
/// Words per entry the Adam kernel writes for a row that stepped: the row, its step count, then its
/// parameters, first and second moments as three 16-float rows.
pub const ADAM_ENTRY_WORDS: u32 = 2 + 3 * 16;

/// What every kernel starts with: the constants, generated from the Rust values so that each is stated once,
/// then prelude.wgsl.
fn header() -> String {
    format!(
        "const TILE_SIZE: u32 = {TILE_SIZE}u;\n\
         const BLOCK: u32 = {BLOCK}u;\n\
         const RADIX: u32 = {}u;\n\
         const RASTER_BATCH: u32 = {RASTER_BATCH}u;\n\
         const PIXELS_PER_INVOCATION: u32 = {PIXELS_PER_INVOCATION}u;\n\
         const BACKWARD_CHUNK: u32 = {BACKWARD_CHUNK}u;\n\
         const ISECT_GRAD_WIDTH: u32 = {ISECT_GRAD_WIDTH}u;\n\
         const NO_GAUSSIAN: u32 = {NO_GAUSSIAN}u;\n\
         const MIN_QUAT_NORM: f32 = {MIN_QUAT_NORM:e}f;\n\
         const SH_C0: f32 = {SH_C0:?}f;\n\
         const FLAG_PARAM_GRADS: u32 = {FLAG_PARAM_GRADS}u;\n\
         const FLAG_ALPHA_TERMS: u32 = {FLAG_ALPHA_TERMS}u;\n\
         const ADAM_SCALE_GRADS: u32 = {ADAM_SCALE_GRADS}u;\n\
         const ADAM_FROZEN: u32 = {ADAM_FROZEN}u;\n\
         const ADAM_ENTRY_WORDS: u32 = {ADAM_ENTRY_WORDS}u;\n{PRELUDE}",
        1u32 << RADIX_BITS
    )
}

const PRELUDE: &str = include_str!("../prelude.wgsl");
const COMMON: &str = include_str!("../common.wgsl");

/// Every kernel, by file.
pub struct Kernels {
    pub project: wgpu::ComputePipeline,
    pub sort_count: wgpu::ComputePipeline,
    pub sort_scatter: wgpu::ComputePipeline,
    pub scan_blocks: wgpu::ComputePipeline,
    pub scan_add: wgpu::ComputePipeline,
    pub tile_counts: wgpu::ComputePipeline,
    pub tile_keys: wgpu::ComputePipeline,
    pub tile_ranges: wgpu::ComputePipeline,
    pub rasterize: wgpu::ComputePipeline,
    pub rasterize_backward: wgpu::ComputePipeline,
    pub project_backward: wgpu::ComputePipeline,
    pub pose_reduce: wgpu::ComputePipeline,
    pub adam: wgpu::ComputePipeline,
}

impl Kernels {
    pub fn new(device: &wgpu::Device) -> Self {
        let raster = |name: &str, source: &str| pipeline(device, name, &format!("{}{COMMON}{source}", header()));
        let plain = |name: &str, source: &str| pipeline(device, name, &format!("{}{source}", header()));
        Self {
            project: raster("project", include_str!("../project.wgsl")),
            sort_count: plain("sort_count", include_str!("../sort_count.wgsl")),
            sort_scatter: plain("sort_scatter", include_str!("../sort_scatter.wgsl")),
            scan_blocks: plain("scan_blocks", include_str!("../scan_blocks.wgsl")),
            scan_add: plain("scan_add", include_str!("../scan_add.wgsl")),
            tile_counts: raster("tile_counts", include_str!("../tile_counts.wgsl")),
            tile_keys: raster("tile_keys", include_str!("../tile_keys.wgsl")),
            tile_ranges: plain("tile_ranges", include_str!("../tile_ranges.wgsl")),
            rasterize: raster("rasterize", include_str!("../rasterize.wgsl")),
            rasterize_backward: raster("rasterize_backward", include_str!("../rasterize_backward.wgsl")),
            project_backward: raster("project_backward", include_str!("../project_backward.wgsl")),
            pose_reduce: plain("pose_reduce", include_str!("../pose_reduce.wgsl")),
            adam: plain("adam", include_str!("../adam.wgsl")),
        }
    }
}

fn pipeline(device: &wgpu::Device, name: &str, source: &str) -> wgpu::ComputePipeline {
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some(name),
        source: wgpu::ShaderSource::Wgsl(source.into()),
    });
    device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some(name),
        layout: None,
        module: &module,
        entry_point: Some("main"),
        compilation_options: Default::default(),
        cache: None,
    })
}
