//! Small helpers over wgpu: buffers, one command encoder's dispatches and read-backs, error scopes.

use dgsg_components::splat::SplatError;
use wgpu::util::DeviceExt;

use crate::context::GpuContext;
use crate::kernels::BLOCK;

/// The most workgroups one dimension of a dispatch may have (WebGPU's guaranteed limit).
const MAX_GROUPS_PER_DIMENSION: u32 = 65_535;

/// The smallest buffer made: wgpu binds no empty buffer, and a binding must hold at least one element of its
/// array (the 64-byte splat and scene-row records are the largest).
const MIN_BUFFER_BYTES: u64 = 64;

/// A storage buffer of at least `bytes` (never under [`MIN_BUFFER_BYTES`]), zeroed.
pub fn storage(ctx: &GpuContext, label: &str, bytes: u64) -> wgpu::Buffer {
    ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: bytes.max(MIN_BUFFER_BYTES).next_multiple_of(4),
        usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    })
}

/// A storage buffer holding `data` (padded to [`MIN_BUFFER_BYTES`]).
pub fn storage_with(ctx: &GpuContext, label: &str, data: &[u8]) -> wgpu::Buffer {
    if data.len() < MIN_BUFFER_BYTES as usize {
        let mut padded = data.to_vec();
        padded.resize(MIN_BUFFER_BYTES as usize, 0);
        return storage_with(ctx, label, &padded);
    }
    ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(label),
        contents: data,
        usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
    })
}

pub fn uniform_with(ctx: &GpuContext, label: &str, data: &[u8]) -> wgpu::Buffer {
    ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(label),
        contents: data,
        usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
    })
}

/// The multi-pass kernels' uniform (prelude.wgsl's `Pass`): element count, digit shift, block count.
pub fn pass_uniform(ctx: &GpuContext, label: &str, n: u32, shift: u32, blocks: u32) -> wgpu::Buffer {
    uniform_with(ctx, label, bytemuck::cast_slice(&[n, shift, blocks, 0]))
}

/// Workgroups for `n` invocations of a 256-wide 1D kernel, folded into a 2D grid past 65 535 (the kernels'
/// `flat_index` unfolds it).
pub fn groups_for(n: u32) -> [u32; 3] {
    let groups = n.div_ceil(BLOCK).max(1);
    let x = groups.min(MAX_GROUPS_PER_DIMENSION);
    [x, groups.div_ceil(x), 1]
}

/// Device polls a read-back waits for its map callback before giving up.
const MAP_POLLS: usize = 4;

/// One command encoder: dispatches, buffer clears and copies, then one submit that reads back what was asked.
pub struct Commands<'a> {
    pub ctx: &'a GpuContext,
    encoder: wgpu::CommandEncoder,
    reads: Vec<(wgpu::Buffer, u64)>,
    /// Out-of-memory and validation error scopes around everything encoded and submitted.
    scopes: (wgpu::ErrorScopeGuard, wgpu::ErrorScopeGuard),
}

/// Runs `work` inside out-of-memory and validation error scopes; an error either caught becomes
/// `SplatError::Device`.
pub fn scoped<T>(ctx: &GpuContext, work: impl FnOnce() -> T) -> Result<T, SplatError> {
    let memory = ctx.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
    let validation = ctx.device.push_error_scope(wgpu::ErrorFilter::Validation);
    let out = work();
    pop_scopes(validation, memory)?;
    Ok(out)
}

fn pop_scopes(validation: wgpu::ErrorScopeGuard, memory: wgpu::ErrorScopeGuard) -> Result<(), SplatError> {
    // Last pushed, first popped.
    let validation = pollster::block_on(validation.pop());
    let memory = pollster::block_on(memory.pop());
    match validation.or(memory) {
        Some(error) => Err(SplatError::Device(one_line(&error))),
        None => Ok(()),
    }
}

/// wgpu's multi-line error report (the error and its causes, a shader's source excerpt) on one line.
pub fn one_line(error: &wgpu::Error) -> String {
    error.to_string().split_whitespace().collect::<Vec<_>>().join(" ")
}

impl<'a> Commands<'a> {
    pub fn new(ctx: &'a GpuContext) -> Self {
        let memory = ctx.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = ctx.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let encoder = ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("dgsg splat") });
        Self { ctx, encoder, reads: Vec::new(), scopes: (validation, memory) }
    }

    /// Runs `pipeline` with `buffers` bound at 0, 1, 2... of group 0.
    pub fn dispatch(&mut self, pipeline: &wgpu::ComputePipeline, buffers: &[&wgpu::Buffer], groups: [u32; 3]) {
        let layout = pipeline.get_bind_group_layout(0);
        let entries: Vec<wgpu::BindGroupEntry> = buffers
            .iter()
            .enumerate()
            .map(|(i, b)| wgpu::BindGroupEntry { binding: i as u32, resource: b.as_entire_binding() })
            .collect();
        let bind_group = self.ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: None,
            layout: &layout,
            entries: &entries,
        });
        let mut pass =
            self.encoder.begin_compute_pass(&wgpu::ComputePassDescriptor { label: None, timestamp_writes: None });
        pass.set_pipeline(pipeline);
        pass.set_bind_group(0, &bind_group, &[]);
        pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
    }

    pub fn clear(&mut self, buffer: &wgpu::Buffer) {
        self.encoder.clear_buffer(buffer, 0, None);
    }

    pub fn copy(&mut self, from: &wgpu::Buffer, from_offset: u64, to: &wgpu::Buffer, to_offset: u64, bytes: u64) {
        self.encoder.copy_buffer_to_buffer(from, from_offset, to, to_offset, bytes);
    }

    /// Asks for `bytes` of `buffer` from `offset` (multiples of 4) back after [`Self::submit`], in the order asked.
    pub fn read(&mut self, buffer: &wgpu::Buffer, offset: u64, bytes: u64) {
        let size = bytes.max(4).next_multiple_of(4);
        let staging = self.ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("dgsg read-back"),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        if bytes > 0 {
            self.encoder.copy_buffer_to_buffer(buffer, offset, &staging, 0, bytes);
        }
        self.reads.push((staging, bytes));
    }

    /// Submits, waits, and returns the bytes asked for with [`Self::read`]. Validation and out-of-memory errors
    /// of the work come back as `SplatError::Device`.
    pub fn submit(self) -> Result<Vec<Vec<u8>>, SplatError> {
        let Commands { ctx, encoder, reads, scopes: (validation, memory) } = self;
        ctx.queue.submit([encoder.finish()]);
        pop_scopes(validation, memory)?;
        let results: Vec<_> = reads
            .iter()
            .map(|(staging, _)| {
                let slot = std::sync::Arc::new(std::sync::Mutex::new(None));
                let sink = slot.clone();
                staging.map_async(wgpu::MapMode::Read, .., move |r| *sink.lock().unwrap() = Some(r));
                slot
            })
            .collect();
        let mut out = Vec::with_capacity(reads.len());
        for ((staging, bytes), slot) in reads.iter().zip(results) {
            // A wait returns once the submission is done; its map callbacks run in that poll or the next.
            for _ in 0..MAP_POLLS {
                if slot.lock().map(|s| s.is_some()).unwrap_or(true) {
                    break;
                }
                ctx.device
                    .poll(wgpu::PollType::wait_indefinitely())
                    .map_err(|e| SplatError::Device(format!("waiting for the GPU: {e}")))?;
            }
            let taken = slot.lock().ok().and_then(|mut s| s.take());
            match taken {
                Some(Ok(())) => {}
                Some(Err(e)) => return Err(SplatError::Device(format!("reading results back: {e}"))),
                None => return Err(SplatError::Device("reading results back: the map never completed".into())),
            }
            let view = staging
                .slice(..)
                .get_mapped_range()
                .map_err(|e| SplatError::Device(format!("reading results back: {e}")))?;
            out.push(view[..*bytes as usize].to_vec());
            drop(view);
            staging.unmap();
        }
        Ok(out)
    }
}

pub fn u32s(bytes: &[u8]) -> Vec<u32> {
    bytemuck::pod_collect_to_vec(bytes)
}

pub fn f32s(bytes: &[u8]) -> Vec<f32> {
    bytemuck::pod_collect_to_vec(bytes)
}
