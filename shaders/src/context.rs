//! The device: which adapter to run on, and opening it.

use std::sync::Arc;

/// Which adapters a backend may run on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AdapterChoice {
    /// A hardware GPU (discrete, integrated or virtual) only: what `--backend auto` looks for.
    Hardware,
    /// Any adapter, a CPU implementation such as Mesa's lavapipe included (hardware preferred): what
    /// `--backend gpu` and the parity tests use.
    Any,
}

/// An open device and its queue.
#[derive(Clone, Debug)]
pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
}

#[derive(Debug, thiserror::Error)]
pub enum ContextError {
    #[error(
        "no GPU adapter: wgpu found no Vulkan device{found} (install a driver; scripts/setup.sh installs Mesa's \
         lavapipe, a CPU Vulkan driver, for tests)"
    )]
    NoAdapter { found: String },
    #[error("GPU adapter {adapter}: opening the device failed: {message}")]
    Device { adapter: String, message: String },
    #[error("GPU adapter {adapter}: building the rasterizer's kernels failed: {message}")]
    Kernels { adapter: String, message: String },
}

fn is_hardware(info: &wgpu::AdapterInfo) -> bool {
    matches!(
        info.device_type,
        wgpu::DeviceType::DiscreteGpu | wgpu::DeviceType::IntegratedGpu | wgpu::DeviceType::VirtualGpu
    )
}

pub fn describe(info: &wgpu::AdapterInfo) -> String {
    format!("{} ({:?}, {:?}, driver {} {})", info.name, info.device_type, info.backend, info.driver, info.driver_info)
}

fn adapters() -> Vec<wgpu::Adapter> {
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    pollster::block_on(instance.enumerate_adapters(wgpu::Backends::VULKAN))
}

/// Opens the best adapter `choice` allows: discrete before integrated before virtual before CPU.
pub fn open(choice: AdapterChoice) -> Result<Arc<GpuContext>, ContextError> {
    let mut candidates = adapters();
    let found = candidates.iter().map(|a| describe(&a.get_info())).collect::<Vec<_>>();
    candidates.retain(|a| choice == AdapterChoice::Any || is_hardware(&a.get_info()));
    let rank = |a: &wgpu::Adapter| match a.get_info().device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 3,
        wgpu::DeviceType::Other => 4,
    };
    candidates.sort_by_key(rank);
    let Some(adapter) = candidates.into_iter().next() else {
        let found = if found.is_empty() {
            String::new()
        } else {
            format!(" of the kind asked for (found: {})", found.join("; "))
        };
        return Err(ContextError::NoAdapter { found });
    };
    let info = adapter.get_info();
    let offered = adapter.limits();
    // The defaults, with the buffer sizes the adapter offers: a map of millions of Gaussians needs storage
    // buffers beyond the default 128 MiB binding.
    let limits = wgpu::Limits {
        max_storage_buffer_binding_size: offered.max_storage_buffer_binding_size,
        max_buffer_size: offered.max_buffer_size,
        max_storage_buffers_per_shader_stage: offered.max_storage_buffers_per_shader_stage.min(16),
        ..wgpu::Limits::default()
    };
    let descriptor = wgpu::DeviceDescriptor {
        label: Some("dgsg splat"),
        required_features: wgpu::Features::empty(),
        required_limits: limits,
        ..Default::default()
    };
    let (device, queue) = pollster::block_on(adapter.request_device(&descriptor))
        .map_err(|e| ContextError::Device { adapter: describe(&info), message: e.to_string() })?;
    // Errors are caught by error scopes around each pass and returned as SplatError::Device; anything that
    // escapes them is logged rather than aborting the process (wgpu's default handler panics).
    device.on_uncaptured_error(Arc::new(|error: wgpu::Error| {
        tracing::error!("GPU device error outside a render: {error}");
    }));
    Ok(Arc::new(GpuContext { device, queue, info }))
}
