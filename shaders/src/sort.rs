//! Host drivers of the two multi-pass kernels: the exclusive prefix sum (scan_blocks → recursive → scan_add)
//! and the stable least-significant-digit radix sort (sort_count → scan → sort_scatter per digit).

use crate::context::GpuContext;
use crate::gpu::{Commands, groups_for, pass_uniform, storage};
use crate::kernels::{BLOCK, Kernels, RADIX_BITS};

/// Exclusive prefix sum of the first `n` u32 of `values`, in place.
pub fn exclusive_scan(commands: &mut Commands, kernels: &Kernels, values: &wgpu::Buffer, n: u32) {
    if n == 0 {
        return;
    }
    let ctx: &GpuContext = commands.ctx;
    let blocks = n.div_ceil(BLOCK);
    let pass = pass_uniform(ctx, "scan pass", n, 0, 0);
    let block_sums = storage(ctx, "scan block sums", blocks as u64 * 4);
    commands.dispatch(&kernels.scan_blocks, &[&pass, values, &block_sums], groups_for(n));
    if blocks > 1 {
        exclusive_scan(commands, kernels, &block_sums, blocks);
        commands.dispatch(&kernels.scan_add, &[&pass, values, &block_sums], groups_for(n));
    }
}

/// Sorts the first `n` (key, value) pairs by the low `bits` of the key, stably; returns the buffers that hold
/// the result (the inputs, or the scratch pair, depending on the number of digit passes).
pub fn radix_sort(
    commands: &mut Commands,
    kernels: &Kernels,
    keys: wgpu::Buffer,
    values: wgpu::Buffer,
    n: u32,
    bits: u32,
) -> (wgpu::Buffer, wgpu::Buffer) {
    let ctx: &GpuContext = commands.ctx;
    if n <= 1 || bits == 0 {
        return (keys, values);
    }
    let blocks = n.div_ceil(BLOCK);
    let digits = 1u32 << RADIX_BITS;
    let counts = storage(ctx, "sort counts", (blocks * digits) as u64 * 4);
    let (mut src_keys, mut src_values) = (keys, values);
    let mut dst_keys = storage(ctx, "sort keys", n as u64 * 4);
    let mut dst_values = storage(ctx, "sort values", n as u64 * 4);
    for shift in (0..bits).step_by(RADIX_BITS as usize) {
        let pass = pass_uniform(ctx, "sort pass", n, shift, blocks);
        commands.dispatch(&kernels.sort_count, &[&pass, &src_keys, &counts], groups_for(n));
        exclusive_scan(commands, kernels, &counts, blocks * digits);
        commands.dispatch(
            &kernels.sort_scatter,
            &[&pass, &src_keys, &src_values, &counts, &dst_keys, &dst_values],
            groups_for(n),
        );
        std::mem::swap(&mut src_keys, &mut dst_keys);
        std::mem::swap(&mut src_values, &mut dst_values);
    }
    (src_keys, src_values)
}

/// Bits needed to hold every value below `count`.
pub fn bits_for(count: u32) -> u32 {
    32 - count.saturating_sub(1).leading_zeros()
}
