//! Stages 2–5: sort by depth, map to tile intersections, sort the intersections by tile (stable), tile ranges.

pub mod depth;
pub mod tiles;
