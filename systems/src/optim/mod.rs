//! Optimizers of the Gaussian map and the camera pose, and pruning.

pub mod adam;
pub mod prune;
pub mod split;
