//! The rasterizer backend every stage renders with, from `[render] backend` (or `--backend`): the CPU
//! reference, or the wgpu backend (`dgsg-wgpu`, the kernels in `shaders/`).

use dgsg_components::backend::SplatRenderer;
use dgsg_components::config::{Config, RenderBackendKind};
use dgsg_wgpu::{AdapterChoice, ContextError, GpuSplat};

use crate::engine::Engine;

/// Installs the configured backend in `engine` (the CPU reference is already there). `gpu` without an
/// adapter is an error; `auto` falls back to the CPU, saying why.
pub fn install_renderer(engine: &mut Engine) -> anyhow::Result<()> {
    let gpu = match engine.world.resource::<Config>().render.backend {
        RenderBackendKind::Cpu => return Ok(()),
        RenderBackendKind::Gpu => GpuSplat::new(AdapterChoice::Any).map_err(|e| {
            anyhow::anyhow!("render.backend = \"gpu\" (or --backend gpu): {e}; use --backend cpu or auto")
        })?,
        RenderBackendKind::Auto => match GpuSplat::new(AdapterChoice::Hardware) {
            Ok(gpu) => gpu,
            Err(ContextError::NoAdapter { .. }) => {
                tracing::debug!("render.backend = \"auto\": no hardware GPU, rendering on the CPU");
                return Ok(());
            }
            Err(e) => {
                tracing::warn!("render.backend = \"auto\": {e}; rendering on the CPU");
                return Ok(());
            }
        },
    };
    tracing::info!("rendering on {}", dgsg_wgpu::context::describe(&gpu.context().info));
    engine.set_renderer(gpu);
    Ok(())
}

/// The name of the backend `engine` renders with (for run.json).
pub fn renderer_name(engine: &Engine) -> String {
    engine.world.get_resource::<SplatRenderer>().map(|r| r.0.name().to_string()).unwrap_or_default()
}
