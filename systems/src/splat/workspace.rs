//! The intermediate buffers of the CPU backend, reused across calls.
//!
//! A forward pass at 10⁶ Gaussians needs some 100–250 MB of per-Gaussian and per-intersection buffers.
//! Allocated afresh each call, they are large enough that the allocator maps them from the kernel and
//! returns them after, so every call pays for the kernel zeroing and faulting in fresh pages. Here a forward
//! pass takes a [`Workspace`] from a small pool and gives it back when its saved state is dropped; a
//! backward pass does the same with its per-intersection gradient buffer. Buffers keep the capacity of the
//! largest render they served.

use std::sync::Mutex;

use super::project::Projected;
use super::rasterize_backward::IsectGrad;
use super::sort::tiles::{Intersections, TileSorted};

/// Every buffer of one forward pass.
#[derive(Debug, Default)]
pub struct Workspace {
    pub chunks: Vec<Projected>,
    pub projected: Projected,
    pub candidates: Vec<u32>,
    pub depth_keys: Vec<u64>,
    pub compact_from_rank: Vec<u32>,
    pub rank_of_compact: Vec<u32>,
    pub tiles_by_rank: Vec<[u32; 4]>,
    pub isects: Intersections,
    pub tile_cursor: Vec<u32>,
    pub sorted: TileSorted,
    pub ranges: Vec<[u32; 2]>,
}

/// Workspaces kept for reuse: as many as renders run at once on a machine like this one (the Associate
/// stage renders candidate masks in parallel), and no more, since each holds the memory of its largest
/// render.
fn pool_limit() -> usize {
    std::thread::available_parallelism().map_or(2, |n| n.get()).clamp(2, 8)
}

static FORWARD: Mutex<Vec<Workspace>> = Mutex::new(Vec::new());
static BACKWARD: Mutex<Vec<Vec<IsectGrad>>> = Mutex::new(Vec::new());

/// A workspace from the pool, or a new one.
pub fn take() -> Workspace {
    FORWARD.lock().ok().and_then(|mut pool| pool.pop()).unwrap_or_default()
}

/// Returns a workspace to the pool (dropped when the pool is full).
pub fn give(workspace: Workspace) {
    if let Ok(mut pool) = FORWARD.lock()
        && pool.len() < pool_limit()
    {
        pool.push(workspace);
    }
}

/// A per-intersection gradient buffer of `len` zeroed entries, from the pool when one is there.
pub fn take_isect_grads(len: usize) -> Vec<IsectGrad> {
    let mut buffer = BACKWARD.lock().ok().and_then(|mut pool| pool.pop()).unwrap_or_default();
    buffer.clear();
    buffer.resize(len, [0.0; super::rasterize_backward::ISECT_GRAD_LEN]);
    buffer
}

pub fn give_isect_grads(buffer: Vec<IsectGrad>) {
    if let Ok(mut pool) = BACKWARD.lock()
        && pool.len() < pool_limit()
    {
        pool.push(buffer);
    }
}
