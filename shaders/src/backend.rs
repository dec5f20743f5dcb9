//! [`GpuSplat`], the wgpu implementation of [`SplatBackend`]: the scene's rows in a device buffer brought up
//! to date by [`SplatBackend::prepare`], and the CPU reference's stages as kernels.
//!
//! Forward: project → radix sort by depth → tile counts → scan → tile keys → stable radix sort by tile →
//! tile ranges → rasterize, with one read-back in the middle (the number of intersections sizes the
//! intersection buffers) and one at the end (the images). Backward: rasterize_backward (per-intersection 2D
//! gradients) → project_backward (per-Gaussian sums, chain rule, camera partials) → pose_reduce, then the
//! pose gradient on the host in f64, as on the CPU.

use std::sync::{Arc, Mutex};

use dgsg_components::config::OptimConfig;
use dgsg_components::scene::SplatScene;
use dgsg_components::splat::{
    DeviceAdam, GaussianGrads, ImageGrads, RenderOptions, RenderOutput, Rendered, SavedForward, SplatBackend,
    SplatCamera, SplatError, SplatGrads, Subset,
};
use dgsg_systems::splat::camera::{CameraFromWorldGrad, CameraModel, pose_gradient};
use dgsg_systems::splat::rasterize_backward::needs_alpha_terms;
use dgsg_systems::splat::sort::tiles::TileGrid;
use dgsg_systems::splat::{check_forward_inputs, check_image_grads, subset_candidates_into};
use glam::{DMat3, DVec3};

use crate::context::{AdapterChoice, ContextError, GpuContext};
use crate::gpu::{Commands, f32s, groups_for, pass_uniform, scoped, storage, storage_with, u32s, uniform_with};
use crate::kernels::{
    ADAM_ENTRY_WORDS, ADAM_FROZEN, ADAM_SCALE_GRADS, FLAG_ALPHA_TERMS, FLAG_PARAM_GRADS, ISECT_GRAD_WIDTH, Kernels,
};
use crate::sort::{bits_for, exclusive_scan, radix_sort};

/// Floats per scene row in the device buffer (the kernels' `GaussianRow`: four vec4).
const ROW_FLOATS: usize = 16;
/// Bytes per projected splat (the kernels' `Splat`).
const SPLAT_BYTES: u64 = 64;
/// Bytes of one camera partial (∂L/∂W as three vec4 columns, ∂L/∂t as a vec4), per candidate and per
/// workgroup sum.
const CAMERA_PARTIAL_BYTES: u64 = 64;
/// Row capacity is grown by this factor, so a map that grows a little each frame reallocates rarely.
const GROWTH: f64 = 1.5;

/// The per-render uniforms (the kernels' `Uniforms`).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct Uniforms {
    w0: [f32; 4],
    w1: [f32; 4],
    w2: [f32; 4],
    t: [f32; 4],
    intrinsics: [f32; 4],
    tan_clamp: [f32; 4],
    settings: [f32; 4],
    settings2: [f32; 4],
    dims: [u32; 4],
    counts: [u32; 4],
}

impl Uniforms {
    /// The uniforms of a render of `candidates` Gaussians (`listed`: rows named in the candidates buffer).
    fn new(model: &CameraModel, options: &RenderOptions, candidates: u32, listed: bool) -> Self {
        let grid = TileGrid::new(model.width, model.height);
        let w = model.rotation;
        let s = &options.settings;
        let bg = options.background;
        Self {
            w0: [w.x_axis.x, w.x_axis.y, w.x_axis.z, 0.0],
            w1: [w.y_axis.x, w.y_axis.y, w.y_axis.z, 0.0],
            w2: [w.z_axis.x, w.z_axis.y, w.z_axis.z, 0.0],
            t: [model.translation.x, model.translation.y, model.translation.z, 0.0],
            intrinsics: [model.fx, model.fy, model.cx, model.cy],
            tan_clamp: [model.tan_x[0], model.tan_x[1], model.tan_y[0], model.tan_y[1]],
            settings: [s.near, s.blur, s.alpha_min, s.alpha_max],
            settings2: [s.transmittance_min, bg[0], bg[1], bg[2]],
            dims: [grid.width, grid.height, grid.tiles_x, grid.tiles_y],
            counts: [candidates, listed as u32, s.depth_planes as u32, 0],
        }
    }

    fn pixels(&self) -> u64 {
        self.dims[0] as u64 * self.dims[1] as u64
    }

    fn tiles(&self) -> u32 {
        self.dims[2] * self.dims[3]
    }
}

/// The device copy of a scene.
struct SceneCopy {
    uid: u64,
    generation: u64,
    rows: usize,
    capacity: usize,
    buffer: wgpu::Buffer,
    /// The optimizer's state, made by the first Adam step on this copy.
    moments: Option<MomentsCopy>,
}

/// The device copy of the scene's Adam moments and step counts, sized to the scene copy's capacity, and the
/// buffer the Adam kernel writes the rows that stepped into.
struct MomentsCopy {
    generation: u64,
    moments: wgpu::Buffer,
    steps: wgpu::Buffer,
    entries: wgpu::Buffer,
}

/// The wgpu backend. Renders are serialized (one device queue); the CPU backend stays the reference.
pub struct GpuSplat {
    ctx: Arc<GpuContext>,
    kernels: Kernels,
    scene: Mutex<Option<SceneCopy>>,
    /// Held for the whole of each forward and backward pass: the engine's stages run on several threads, and
    /// a pass's submit-then-read must not interleave with another's (one thread's device poll would run the
    /// other's read-back callbacks).
    gate: Mutex<()>,
    name: String,
}

impl GpuSplat {
    /// Opens a device of the kind `choice` allows and builds every kernel.
    pub fn new(choice: AdapterChoice) -> Result<Self, ContextError> {
        let ctx = crate::context::open(choice)?;
        let adapter = crate::context::describe(&ctx.info);
        Self::with_context(ctx).map_err(|e| ContextError::Kernels { adapter, message: e.to_string() })
    }

    pub fn with_context(ctx: Arc<GpuContext>) -> Result<Self, SplatError> {
        let kernels = scoped(&ctx, || Kernels::new(&ctx.device))?;
        let name = format!("gpu ({})", ctx.info.name);
        Ok(Self { ctx, kernels, scene: Mutex::new(None), gate: Mutex::new(()), name })
    }

    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }

    /// Held for the whole of a pass (see `gate`).
    fn pass_gate(&self) -> Result<std::sync::MutexGuard<'_, ()>, SplatError> {
        self.gate.lock().map_err(|_| SplatError::Device("backend lock poisoned".into()))
    }

    fn held_scene(&self) -> Result<std::sync::MutexGuard<'_, Option<SceneCopy>>, SplatError> {
        self.scene.lock().map_err(|_| SplatError::Device("scene lock poisoned".into()))
    }

    /// The scene's device buffer, uploaded or brought up to date.
    fn scene_buffer(&self, scene: &SplatScene) -> Result<wgpu::Buffer, SplatError> {
        let mut held = self.held_scene()?;
        let rows = scene.len();
        let reusable = held.as_ref().is_some_and(|h| h.uid == scene.uid() && h.capacity >= rows);
        if !reusable {
            let capacity = ((rows as f64 * GROWTH) as usize).max(1024);
            let buffer = storage(&self.ctx, "scene rows", (capacity * ROW_FLOATS * 4) as u64);
            upload_rows(&self.ctx, &buffer, scene, 0..rows);
            *held = Some(SceneCopy {
                uid: scene.uid(),
                generation: scene.generation(),
                rows,
                capacity,
                buffer,
                moments: None,
            });
        } else if let Some(h) = held.as_mut()
            && (h.generation != scene.generation() || h.rows != rows)
        {
            for run in changed_runs(scene, h.generation) {
                upload_rows(&self.ctx, &h.buffer, scene, run);
            }
            h.generation = scene.generation();
            h.rows = rows;
        }
        Ok(held.as_ref().map(|h| h.buffer.clone()).expect("set above"))
    }

    /// The forward pass.
    pub fn forward(
        &self,
        scene: &SplatScene,
        subset: Subset,
        camera: &SplatCamera,
        options: &RenderOptions,
    ) -> Result<(RenderOutput, GpuForward), SplatError> {
        check_forward_inputs(scene.params(), camera, options)?;
        if scene.len() > u32::MAX as usize / 2 {
            return Err(SplatError::Device(format!("{} Gaussians: the GPU backend indexes at most 2³¹", scene.len())));
        }
        let listed = match subset.rows(scene) {
            Some(rows) => {
                let mut candidates = Vec::new();
                subset_candidates_into(rows, scene.len(), &mut candidates)?;
                Some(candidates)
            }
            None => None,
        };
        let _gate = self.pass_gate()?;
        let ctx = &*self.ctx;
        let k = &self.kernels;
        let rows_buffer = self.scene_buffer(scene)?;
        let n = listed.as_ref().map_or(scene.len(), Vec::len) as u32;
        let candidates = match &listed {
            Some(rows) => storage_with(ctx, "candidates", bytemuck::cast_slice(rows)),
            None => storage(ctx, "candidates (all rows)", 16),
        };
        let model = CameraModel::new(camera, &options.settings);
        let uniforms = Uniforms::new(&model, options, n, listed.is_some());
        let (tiles, pixels) = (uniforms.tiles(), uniforms.pixels());
        let uniform = uniform_with(ctx, "uniforms", bytemuck::bytes_of(&uniforms));

        // Part 1: project, depth sort, per-rank tile counts and their offsets.
        let splats = storage(ctx, "splats", n as u64 * SPLAT_BYTES);
        let depth_keys = storage(ctx, "depth keys", n as u64 * 4);
        let depth_values = storage(ctx, "depth values", n as u64 * 4);
        let visible = storage(ctx, "visible count", 4);
        let offsets = storage(ctx, "tile offsets", (n as u64 + 1) * 4);
        let rank_from_candidate = storage(ctx, "rank of candidate", n as u64 * 4);
        let total = storage(ctx, "intersections", 4);
        let mut commands = Commands::new(ctx);
        let candidate_from_rank = if n > 0 {
            commands.dispatch(
                &k.project,
                &[&uniform, &rows_buffer, &candidates, &splats, &depth_keys, &depth_values, &visible],
                groups_for(n),
            );
            let (_, by_depth) = radix_sort(&mut commands, k, depth_keys, depth_values, n, 32);
            commands.dispatch(
                &k.tile_counts,
                &[&uniform, &splats, &by_depth, &offsets, &rank_from_candidate],
                groups_for(n + 1),
            );
            exclusive_scan(&mut commands, k, &offsets, n + 1);
            commands.copy(&offsets, n as u64 * 4, &total, 0, 4);
            by_depth
        } else {
            depth_values
        };
        commands.read(&total, 0, 4);
        commands.read(&visible, 0, 4);
        let read = commands.submit()?;
        let intersections = u32s(&read[0])[0];
        let visible_count = u32s(&read[1])[0];

        // Part 2: intersections, their sort by tile, ranges, and the blend.
        let ranges = storage(ctx, "tile ranges", tiles as u64 * 8);
        let out_pixels = storage(ctx, "pixels", pixels * 16);
        let out_state = storage(ctx, "pixel state", pixels * 16);
        let candidate_from_sorted = storage(ctx, "candidate of sorted", intersections as u64 * 4);
        let sorted_from_index = storage(ctx, "sorted of intersection", intersections as u64 * 4);
        let mut commands = Commands::new(ctx);
        if intersections > 0 {
            let isect_tiles = storage(ctx, "intersection tiles", intersections as u64 * 4);
            let isect_index = storage(ctx, "intersection index", intersections as u64 * 4);
            let isect_candidate = storage(ctx, "intersection candidate", intersections as u64 * 4);
            commands.dispatch(
                &k.tile_keys,
                &[&uniform, &splats, &candidate_from_rank, &offsets, &isect_tiles, &isect_index, &isect_candidate],
                groups_for(n),
            );
            let (sorted_tiles, sorted_index) =
                radix_sort(&mut commands, k, isect_tiles, isect_index, intersections, bits_for(tiles));
            commands.dispatch(
                &k.tile_ranges,
                &[
                    &sorted_tiles,
                    &sorted_index,
                    &isect_candidate,
                    &total,
                    &ranges,
                    &candidate_from_sorted,
                    &sorted_from_index,
                ],
                groups_for(intersections),
            );
        }
        commands.dispatch(
            &k.rasterize,
            &[&uniform, &splats, &candidate_from_sorted, &ranges, &candidates, &out_pixels, &out_state],
            [uniforms.dims[2], uniforms.dims[3], 1],
        );
        commands.read(&out_pixels, 0, pixels * 16);
        commands.read(&out_state, 0, pixels * 16);
        let read = commands.submit()?;
        let color_depth = f32s(&read[0]);
        let state = u32s(&read[1]);
        let images = RenderOutput {
            width: model.width,
            height: model.height,
            color: color_depth.chunks_exact(4).map(|p| [p[0], p[1], p[2]]).collect(),
            depth: color_depth.chunks_exact(4).map(|p| p[3]).collect(),
            alpha: state.chunks_exact(4).map(|s| 1.0 - f32::from_bits(s[0])).collect(),
            dominant: state.chunks_exact(4).map(|s| s[2]).collect(),
        };
        let saved = GpuForward {
            model,
            options: *options,
            scene_uid: scene.uid(),
            scene_generation: scene.generation(),
            rows: scene.len(),
            candidates_count: n,
            visible: visible_count,
            intersections,
            uniforms,
            candidates,
            splats,
            rank_from_candidate,
            offsets,
            sorted_from_index,
            candidate_from_sorted,
            ranges,
            pixel_state: out_state,
        };
        Ok((images, saved))
    }

    /// The backward pass of [`Self::forward`]; `with_params: false` computes the pose gradient alone.
    pub fn backward_with(
        &self,
        scene: &SplatScene,
        saved: &GpuForward,
        v_images: &ImageGrads,
        with_params: bool,
    ) -> Result<SplatGrads, SplatError> {
        check_saved(scene, saved, v_images)?;
        let n = saved.candidates_count;
        let rows = scene.len();
        let mut grads = SplatGrads {
            gaussians: if with_params { GaussianGrads::zeros(rows) } else { GaussianGrads::default() },
            v_pose: [0.0; 6],
        };
        if n == 0 || saved.intersections == 0 {
            return Ok(grads);
        }
        let _gate = self.pass_gate()?;
        let ctx = &*self.ctx;
        let rows_buffer = self.scene_buffer(scene)?;
        let v_rows = storage(ctx, "row gradients", if with_params { (rows * ROW_FLOATS * 4) as u64 } else { 16 });
        let blocks = n.div_ceil(crate::kernels::BLOCK);
        let sums = storage(ctx, "camera sums", blocks as u64 * CAMERA_PARTIAL_BYTES);
        let reduce_pass = pass_uniform(ctx, "reduce pass", n, 0, 0);
        let mut commands = Commands::new(ctx);
        let flags = if with_params { FLAG_PARAM_GRADS } else { 0 };
        let camera_partials = self.encode_backward(&mut commands, saved, &rows_buffer, v_images, flags, &v_rows);
        commands.dispatch(&self.kernels.pose_reduce, &[&reduce_pass, &camera_partials, &sums], groups_for(n));
        commands.read(&sums, 0, blocks as u64 * CAMERA_PARTIAL_BYTES);
        if with_params {
            commands.read(&v_rows, 0, (rows * ROW_FLOATS * 4) as u64);
        }
        let read = commands.submit()?;
        let sums = f32s(&read[0]);
        let mut camera_grad = CameraFromWorldGrad::default();
        for block in sums.chunks_exact(CAMERA_PARTIAL_BYTES as usize / 4) {
            let col = |c: usize| DVec3::new(block[4 * c] as f64, block[4 * c + 1] as f64, block[4 * c + 2] as f64);
            camera_grad.v_rotation += DMat3::from_cols(col(0), col(1), col(2));
            camera_grad.v_translation += col(3);
        }
        grads.v_pose = pose_gradient(&camera_grad, &saved.model);
        if with_params {
            for (i, r) in f32s(&read[1]).chunks_exact(ROW_FLOATS).enumerate() {
                set_grads_row(&mut grads.gaussians, i, r);
            }
        }
        Ok(grads)
    }

    /// Encodes rasterize_backward and project_backward of `saved` (per-Gaussian gradients into `v_rows` when
    /// `flags` has FLAG_PARAM_GRADS); returns the per-candidate camera partials.
    fn encode_backward(
        &self,
        commands: &mut Commands,
        saved: &GpuForward,
        rows_buffer: &wgpu::Buffer,
        v_images: &ImageGrads,
        flags: u32,
        v_rows: &wgpu::Buffer,
    ) -> wgpu::Buffer {
        let ctx = &*self.ctx;
        let k = &self.kernels;
        let n = saved.candidates_count;
        let alpha_terms = needs_alpha_terms(saved.options.background, v_images);
        let mut uniforms = saved.uniforms;
        uniforms.counts[3] = flags | if alpha_terms { FLAG_ALPHA_TERMS } else { 0 };
        let uniform = uniform_with(ctx, "uniforms (backward)", bytemuck::bytes_of(&uniforms));
        let v_pixels: Vec<[f32; 4]> =
            v_images.v_color.iter().zip(&v_images.v_depth).map(|(c, d)| [c[0], c[1], c[2], *d]).collect();
        let v_pixels = storage_with(ctx, "v_pixels", bytemuck::cast_slice(&v_pixels));
        let v_alpha = storage_with(ctx, "v_alpha", bytemuck::cast_slice(&v_images.v_alpha));
        let isect_grads =
            storage(ctx, "intersection gradients", saved.intersections as u64 * ISECT_GRAD_WIDTH as u64 * 4);
        let camera_partials = storage(ctx, "camera partials", n as u64 * CAMERA_PARTIAL_BYTES);
        commands.dispatch(
            &k.rasterize_backward,
            &[
                &uniform,
                &saved.splats,
                &saved.candidate_from_sorted,
                &saved.ranges,
                &saved.pixel_state,
                &v_pixels,
                &v_alpha,
                &isect_grads,
            ],
            [uniforms.dims[2], uniforms.dims[3], 1],
        );
        commands.dispatch(
            &k.project_backward,
            &[
                &uniform,
                rows_buffer,
                &saved.candidates,
                &saved.rank_from_candidate,
                &saved.offsets,
                &saved.sorted_from_index,
                &isect_grads,
                v_rows,
                &camera_partials,
            ],
            groups_for(n),
        );
        camera_partials
    }

    /// One Adam step with gradients from the host (`grads`, one entry per row) instead of a backward pass:
    /// the Adam kernel alone, for its parity test. Otherwise as [`DeviceAdam::backward_adam`].
    pub fn adam_step(
        &self,
        scene: &mut SplatScene,
        grads: &GaussianGrads,
        optim: &OptimConfig,
        frozen: Option<&[bool]>,
    ) -> Result<Vec<u32>, SplatError> {
        if grads.len() != scene.len() {
            return Err(SplatError::Length { what: "gradients", got: grads.len(), expected: scene.len() });
        }
        self.adam_with(scene, RowGradients::Host(grads), &[], optim, frozen)
    }

    fn adam_with(
        &self,
        scene: &mut SplatScene,
        gradients: RowGradients,
        v_log_scales: &[[f32; 3]],
        optim: &OptimConfig,
        frozen: Option<&[bool]>,
    ) -> Result<Vec<u32>, SplatError> {
        let rows = scene.len();
        if !v_log_scales.is_empty() && v_log_scales.len() != rows {
            return Err(SplatError::Length { what: "v_log_scales", got: v_log_scales.len(), expected: rows });
        }
        if let Some(f) = frozen
            && f.len() != rows
        {
            return Err(SplatError::Length { what: "frozen", got: f.len(), expected: rows });
        }
        if let RowGradients::Backward(saved, v_images) = gradients {
            check_saved(scene, saved, v_images)?;
        }
        if rows == 0 {
            return Ok(Vec::new());
        }
        let _gate = self.pass_gate()?;
        let result = self.run_adam(scene, gradients, v_log_scales, optim, frozen);
        let entries = match result {
            Ok(entries) => entries,
            Err(e) => {
                // The device copy may have stepped while the host's did not: start over from the host's.
                if let Ok(mut held) = self.held_scene() {
                    *held = None;
                }
                return Err(e);
            }
        };
        let moved = apply_entries(scene, &entries);
        // The device's rows and moments are the host's again, at the generation the stamps reached.
        let mut held = self.held_scene()?;
        if let Some(h) = held.as_mut() {
            h.generation = scene.generation();
            if let Some(m) = h.moments.as_mut() {
                m.generation = scene.generation();
            }
        }
        Ok(moved)
    }

    /// Runs the step on the device and reads back the entries of the rows that stepped.
    fn run_adam(
        &self,
        scene: &SplatScene,
        gradients: RowGradients,
        v_log_scales: &[[f32; 3]],
        optim: &OptimConfig,
        frozen: Option<&[bool]>,
    ) -> Result<Vec<u32>, SplatError> {
        let ctx = &*self.ctx;
        let rows = scene.len();
        let rows_buffer = self.scene_buffer(scene)?;
        let (moments, steps, entries) = self.moments_buffers(scene)?;
        let mut commands = Commands::new(ctx);
        let v_rows = match gradients {
            RowGradients::Host(grads) => {
                let packed: Vec<f32> = (0..rows).flat_map(|r| grads_row(grads, r)).collect();
                storage_with(ctx, "row gradients (host)", bytemuck::cast_slice(&packed))
            }
            RowGradients::Backward(saved, v_images) => {
                let v_rows = storage(ctx, "row gradients", (rows * ROW_FLOATS * 4) as u64);
                if saved.candidates_count > 0 && saved.intersections > 0 {
                    self.encode_backward(&mut commands, saved, &rows_buffer, v_images, FLAG_PARAM_GRADS, &v_rows);
                }
                v_rows
            }
        };
        let mut flags = 0;
        let mut extras: Vec<u32> = Vec::new();
        if v_log_scales.iter().any(|s| s.iter().any(|v| *v != 0.0)) {
            flags |= ADAM_SCALE_GRADS;
            extras.extend(v_log_scales.iter().flatten().map(|v| v.to_bits()));
        }
        let frozen_at = extras.len() as u32;
        if let Some(f) = frozen {
            flags |= ADAM_FROZEN;
            extras.extend(
                f.chunks(32).map(|bits| bits.iter().enumerate().fold(0u32, |word, (i, &b)| word | (b as u32) << i)),
            );
        }
        let extras = storage_with(ctx, "adam extras", bytemuck::cast_slice(&extras));
        let uniforms = AdamUniforms {
            lr: [optim.lr_mean, optim.lr_log_scale, optim.lr_rotation, optim.lr_sh0],
            lr_opacity_betas: [optim.lr_opacity, optim.beta1, optim.beta2, optim.epsilon],
            counts: [rows as u32, flags, frozen_at, 0],
        };
        let uniform = uniform_with(ctx, "adam uniforms", bytemuck::bytes_of(&uniforms));
        let count = storage(ctx, "adam entry count", 4);
        commands.dispatch(
            &self.kernels.adam,
            &[&uniform, &rows_buffer, &v_rows, &extras, &moments, &steps, &count, &entries],
            groups_for(rows as u32),
        );
        commands.read(&count, 0, 4);
        let stepped = u32s(&commands.submit()?[0])[0] as u64;
        if stepped == 0 {
            return Ok(Vec::new());
        }
        let mut commands = Commands::new(ctx);
        commands.read(&entries, 0, stepped * ADAM_ENTRY_WORDS as u64 * 4);
        Ok(u32s(&commands.submit()?[0]))
    }

    /// The device's moments, step counts and Adam entry buffer for the scene held, uploaded or brought up to
    /// date (the rows changed since the generation they were last in step with the host).
    fn moments_buffers(&self, scene: &SplatScene) -> Result<(wgpu::Buffer, wgpu::Buffer, wgpu::Buffer), SplatError> {
        let mut held = self.held_scene()?;
        let h = held.as_mut().ok_or_else(|| SplatError::Device("no scene on the device".into()))?;
        let rows = scene.len();
        match &mut h.moments {
            Some(m) => {
                for run in changed_runs(scene, m.generation) {
                    upload_moments(&self.ctx, &m.moments, &m.steps, scene, run);
                }
                m.generation = scene.generation();
            }
            None => {
                let moments = storage(&self.ctx, "adam moments", (h.capacity * 2 * ROW_FLOATS * 4) as u64);
                let steps = storage(&self.ctx, "adam steps", (h.capacity * 4) as u64);
                let entries = storage(&self.ctx, "adam entries", h.capacity as u64 * ADAM_ENTRY_WORDS as u64 * 4);
                upload_moments(&self.ctx, &moments, &steps, scene, 0..rows);
                h.moments = Some(MomentsCopy { generation: scene.generation(), moments, steps, entries });
            }
        }
        let m = h.moments.as_ref().expect("set above");
        Ok((m.moments.clone(), m.steps.clone(), m.entries.clone()))
    }
}

/// Where the Adam kernel's gradients come from.
#[derive(Clone, Copy)]
enum RowGradients<'a> {
    /// The backward pass of a forward pass, computed on the device.
    Backward(&'a GpuForward, &'a ImageGrads),
    /// Given by the host.
    Host(&'a GaussianGrads),
}

/// The Adam kernel's uniforms (adam.wgsl's `AdamUniforms`).
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct AdamUniforms {
    lr: [f32; 4],
    lr_opacity_betas: [f32; 4],
    counts: [u32; 4],
}

/// The backward pass's checks: the scene and generation the forward pass rendered, image gradients of its size.
fn check_saved(scene: &SplatScene, saved: &GpuForward, v_images: &ImageGrads) -> Result<(), SplatError> {
    // The forward pass checked the parameters; the same scene at the same generation has the same ones.
    if scene.len() != saved.rows {
        return Err(SplatError::Length {
            what: "Gaussians (vs the forward pass)",
            got: scene.len(),
            expected: saved.rows,
        });
    }
    if scene.uid() != saved.scene_uid || scene.generation() != saved.scene_generation {
        return Err(SplatError::StaleSavedState);
    }
    check_image_grads(v_images, saved.uniforms.pixels() as usize)
}

/// Writes the Adam kernel's entries into the host's rows and moments and stamps those rows in ascending order;
/// returns them.
fn apply_entries(scene: &mut SplatScene, entries: &[u32]) -> Vec<u32> {
    let mut by_row: Vec<&[u32]> = entries.chunks_exact(ADAM_ENTRY_WORDS as usize).collect();
    by_row.sort_unstable_by_key(|e| e[0]);
    let (params, moments) = scene.params_and_moments_mut();
    let floats = |words: &[u32]| -> [f32; ROW_FLOATS] { std::array::from_fn(|i| f32::from_bits(words[i])) };
    for e in &by_row {
        let r = e[0] as usize;
        moments.steps[r] = e[1];
        let p = floats(&e[2..18]);
        params.means[r] = [p[0], p[1], p[2]];
        params.opacity_logits[r] = p[3];
        params.log_scales[r] = [p[4], p[5], p[6]];
        params.rotations[r] = [p[8], p[9], p[10], p[11]];
        params.sh0[r] = [p[12], p[13], p[14]];
        set_grads_row(&mut moments.first, r, &floats(&e[18..34]));
        set_grads_row(&mut moments.second, r, &floats(&e[34..50]));
    }
    let rows: Vec<u32> = by_row.iter().map(|e| e[0]).collect();
    scene.mark_changed(rows.iter().copied());
    rows
}

/// Contiguous runs of the rows changed since `generation`, one write each.
fn changed_runs(scene: &SplatScene, generation: u64) -> Vec<std::ops::Range<usize>> {
    let mut runs: Vec<std::ops::Range<usize>> = Vec::new();
    for row in scene.rows_changed_since(generation) {
        let row = row as usize;
        match runs.last_mut() {
            Some(r) if r.end == row => r.end += 1,
            _ => runs.push(row..row + 1),
        }
    }
    runs
}

/// Sets entry `r` of gradients (or moments) from a row in the device rows' layout ([`grads_row`]'s inverse).
fn set_grads_row(g: &mut GaussianGrads, r: usize, row: &[f32]) {
    g.v_means[r] = [row[0], row[1], row[2]];
    g.v_opacity_logits[r] = row[3];
    g.v_log_scales[r] = [row[4], row[5], row[6]];
    g.v_rotations[r] = [row[8], row[9], row[10], row[11]];
    g.v_sh0[r] = [row[12], row[13], row[14]];
}

/// A row of gradients (or moments) in the device rows' layout.
fn grads_row(g: &GaussianGrads, r: usize) -> [f32; ROW_FLOATS] {
    let [mx, my, mz] = g.v_means[r];
    let [sx, sy, sz] = g.v_log_scales[r];
    let [q0, q1, q2, q3] = g.v_rotations[r];
    let [c0, c1, c2] = g.v_sh0[r];
    [mx, my, mz, g.v_opacity_logits[r], sx, sy, sz, 0.0, q0, q1, q2, q3, c0, c1, c2, 0.0]
}

/// Writes the moments and step counts of rows `range` into the device buffers.
fn upload_moments(
    ctx: &GpuContext,
    moments: &wgpu::Buffer,
    steps: &wgpu::Buffer,
    scene: &SplatScene,
    range: std::ops::Range<usize>,
) {
    if range.is_empty() {
        return;
    }
    let m = scene.moments();
    let packed: Vec<f32> =
        range.clone().flat_map(|r| grads_row(&m.first, r).into_iter().chain(grads_row(&m.second, r))).collect();
    ctx.queue.write_buffer(moments, (range.start * 2 * ROW_FLOATS * 4) as u64, bytemuck::cast_slice(&packed));
    ctx.queue.write_buffer(steps, (range.start * 4) as u64, bytemuck::cast_slice(&m.steps[range]));
}

/// Writes rows `range` of the scene into the device buffer.
fn upload_rows(ctx: &GpuContext, buffer: &wgpu::Buffer, scene: &SplatScene, range: std::ops::Range<usize>) {
    if range.is_empty() {
        return;
    }
    let p = scene.params();
    let mut packed = Vec::with_capacity(range.len() * ROW_FLOATS);
    for r in range.clone() {
        let [mx, my, mz] = p.means[r];
        let [sx, sy, sz] = p.log_scales[r];
        let [c0, c1, c2] = p.sh0[r];
        packed.extend_from_slice(&[mx, my, mz, p.opacity_logits[r], sx, sy, sz, 0.0]);
        packed.extend_from_slice(&p.rotations[r]);
        packed.extend_from_slice(&[c0, c1, c2, 0.0]);
    }
    ctx.queue.write_buffer(buffer, (range.start * ROW_FLOATS * 4) as u64, bytemuck::cast_slice(&packed));
}

/// What the GPU forward pass keeps for its backward pass: device buffers, and what they were made from.
pub struct GpuForward {
    /// The camera as the kernels saw it (the pose gradient's last step needs it).
    pub model: CameraModel,
    pub options: RenderOptions,
    scene_uid: u64,
    scene_generation: u64,
    rows: usize,
    pub candidates_count: u32,
    pub visible: u32,
    pub intersections: u32,
    uniforms: Uniforms,
    candidates: wgpu::Buffer,
    splats: wgpu::Buffer,
    rank_from_candidate: wgpu::Buffer,
    offsets: wgpu::Buffer,
    sorted_from_index: wgpu::Buffer,
    candidate_from_sorted: wgpu::Buffer,
    ranges: wgpu::Buffer,
    pixel_state: wgpu::Buffer,
}

impl GpuForward {
    /// Reads back the stage outputs, for the stage-by-stage parity tests.
    pub fn read_stages(&self, gpu: &GpuSplat) -> Result<StageOutputs, SplatError> {
        let n = self.candidates_count as u64;
        let m = self.intersections as u64;
        let _gate = gpu.pass_gate()?;
        let mut commands = Commands::new(&gpu.ctx);
        commands.read(&self.splats, 0, n * SPLAT_BYTES);
        commands.read(&self.rank_from_candidate, 0, n * 4);
        commands.read(&self.offsets, 0, (n + 1) * 4);
        commands.read(&self.candidate_from_sorted, 0, m * 4);
        commands.read(&self.ranges, 0, self.uniforms.tiles() as u64 * 8);
        commands.read(&self.pixel_state, 0, self.uniforms.pixels() * 16);
        let read = commands.submit()?;
        let splats = f32s(&read[0]);
        let raw = u32s(&read[0]);
        let ranges = u32s(&read[4]);
        let state = u32s(&read[5]);
        Ok(StageOutputs {
            splats: (0..n as usize)
                .map(|i| {
                    let f = &splats[16 * i..16 * i + 16];
                    let r = &raw[16 * i + 12..16 * i + 16];
                    StageSplat {
                        xy: [f[0], f[1]],
                        depth: f[2],
                        opacity: f[3],
                        conic: [f[4], f[5], f[6]],
                        color: [f[8], f[9], f[10]],
                        depth_slope: [f[7], f[11]],
                        rect: [r[0], r[1], r[2], r[3]],
                    }
                })
                .collect(),
            rank_from_candidate: u32s(&read[1]),
            offsets: u32s(&read[2]),
            candidate_from_sorted: u32s(&read[3]),
            ranges: ranges.chunks_exact(2).map(|r| [r[0], r[1]]).collect(),
            contrib_end: state.chunks_exact(4).map(|s| s[1]).collect(),
        })
    }
}

/// One projected candidate as the GPU wrote it (an empty `rect` for a culled one).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StageSplat {
    pub xy: [f32; 2],
    pub depth: f32,
    pub opacity: f32,
    pub conic: [f32; 3],
    pub color: [f32; 3],
    pub rect: [u32; 4],
    pub depth_slope: [f32; 2],
}

/// The GPU forward pass's stage outputs, by candidate (the sorted, unique subset rows, or every row).
#[derive(Clone, Debug)]
pub struct StageOutputs {
    pub splats: Vec<StageSplat>,
    pub rank_from_candidate: Vec<u32>,
    /// The intersections of depth rank r are `offsets[r]..offsets[r + 1]`.
    pub offsets: Vec<u32>,
    /// Per tile-sorted intersection, its candidate.
    pub candidate_from_sorted: Vec<u32>,
    pub ranges: Vec<[u32; 2]>,
    pub contrib_end: Vec<u32>,
}

impl SplatBackend for GpuSplat {
    fn name(&self) -> &str {
        &self.name
    }

    fn prepare(&self, scene: &SplatScene) -> Result<(), SplatError> {
        let _gate = self.pass_gate()?;
        self.scene_buffer(scene).map(|_| ())
    }

    fn render(
        &self,
        scene: &SplatScene,
        subset: Subset,
        camera: &SplatCamera,
        options: &RenderOptions,
    ) -> Result<Rendered, SplatError> {
        let (images, saved) = self.forward(scene, subset, camera, options)?;
        Ok(Rendered { images, saved: SavedForward(Box::new(saved)) })
    }

    fn backward(
        &self,
        scene: &SplatScene,
        rendered: &Rendered,
        v_images: &ImageGrads,
    ) -> Result<SplatGrads, SplatError> {
        self.backward_with(scene, rendered.saved.downcast(self.name())?, v_images, true)
    }

    fn backward_pose(
        &self,
        scene: &SplatScene,
        rendered: &Rendered,
        v_images: &ImageGrads,
    ) -> Result<[f32; 6], SplatError> {
        Ok(self.backward_with(scene, rendered.saved.downcast(self.name())?, v_images, false)?.v_pose)
    }

    fn device_adam(&self) -> Option<&dyn DeviceAdam> {
        Some(self)
    }
}

impl DeviceAdam for GpuSplat {
    fn backward_adam(
        &self,
        scene: &mut SplatScene,
        rendered: &Rendered,
        v_images: &ImageGrads,
        v_log_scales: &[[f32; 3]],
        optim: &OptimConfig,
        frozen: Option<&[bool]>,
    ) -> Result<Vec<u32>, SplatError> {
        let saved = rendered.saved.downcast(self.name())?;
        self.adam_with(scene, RowGradients::Backward(saved, v_images), v_log_scales, optim, frozen)
    }
}
