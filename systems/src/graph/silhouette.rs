//! Which of an instance's Gaussians its own masks cover: a node's geometry at the resolution of the masks,
//! not of the voxels.
//!
//! An instance owns the Gaussians of the voxels that voted for it, and a voxel votes as a whole: one that a
//! mask covers in part (an object's outline runs through most of its border voxels) brings every Gaussian
//! in it, the table top's around a keyboard or a mug's base as well as the object's. With 3 cm voxels that
//! grew the box of a 7 cm mug or a 14 cm deep keyboard by up to a voxel on each side (the office's
//! keyboards 20–22 cm deep, a mug 19 × 16 cm for 9 × 9; IoU with their true boxes 0.24–0.38). A Gaussian
//! centre projects to a pixel, and the masks of the views that saw it say whether it is the object: kept
//! when at least `min_share` of those views have it inside the instance's mask, or within
//! [`OUTLINE_REACH_PX`] of it.

use super::best_view::{surface_pixel, visible_pixel};
use dgsg_components::instance::{MaskCrop, ViewObservation};
use dgsg_components::keyframe::ViewArchive;
use glam::Vec3;

/// How far outside a mask (in pixels, either axis) a centre still counts as inside. The Gaussians on an
/// object's outline are the ones that give its box its width, and their centres sit at the outline, where a
/// detector's mask edge jitters (the scenario oracle's by ±1 px) and a centre rounds to one pixel: with no
/// reach the majority of views put part of a rim out (the tabletop's revisit: Acc@0.5 75 % with none, 85 %
/// with two pixels). Two pixels are 2–3 cm where the living room's camera is 3–4 m away, which brought
/// neighbours back in (its Acc@0.5 81 / 75 % in the two sessions, 85 / 78 % with none and with one).
pub const OUTLINE_REACH_PX: u32 = 1;

/// Whether pixel (u, v) and its four neighbours are all in `mask`: a pixel off the outline, where a
/// detector's mask edge jitters (the oracle's by a pixel either way) and an occlusion edge puts what lies
/// behind the object next to it in the image.
fn inside_mask_interior(mask: &MaskCrop, u: u32, v: u32) -> bool {
    mask.contains(u, v)
        && u > 0
        && v > 0
        && mask.contains(u - 1, v)
        && mask.contains(u + 1, v)
        && mask.contains(u, v - 1)
        && mask.contains(u, v + 1)
}

/// Whether pixel (u, v) is in `mask` or within [`OUTLINE_REACH_PX`] of a pixel that is.
fn near_mask(mask: &MaskCrop, u: u32, v: u32) -> bool {
    if mask.contains(u, v) {
        return true;
    }
    let r = OUTLINE_REACH_PX;
    let [x0, y0, x1, y1] = mask.bbox;
    if u + r < x0 || v + r < y0 || u >= x1 + r || v >= y1 + r {
        return false;
    }
    (v.saturating_sub(r)..=v + r).any(|y| (u.saturating_sub(r)..=u + r).any(|x| mask.contains(x, y)))
}

/// The views a Gaussian is checked in, one list per session: of `observations`, those taken since the
/// instance stands where it is (sessions from `placed_in`, its `Born` session, on: a moved instance keeps
/// the views from before its move, whose masks are where it stood, and is born again where the revisit
/// found it), at most `max_views` per session, evenly spaced over it so that they look from different
/// places. Each session judges on its own (see [`covered_by_sessions`]). Indices into `observations`.
pub fn checked_views(observations: &[ViewObservation], placed_in: u32, max_views: usize) -> Vec<Vec<usize>> {
    // One pass over the observations, grouped by session in ascending order.
    let mut by_session: std::collections::BTreeMap<u32, Vec<usize>> = Default::default();
    for (i, o) in observations.iter().enumerate().filter(|(_, o)| o.view.session >= placed_in) {
        by_session.entry(o.view.session).or_default().push(i);
    }
    by_session
        .into_values()
        .map(|of_session| {
            if of_session.len() <= max_views {
                return of_session;
            }
            // Evenly spaced, first and last included.
            (0..max_views).map(|k| of_session[k * (of_session.len() - 1) / (max_views - 1).max(1)]).collect()
        })
        .collect()
}

/// For each of `centers`, whether every session of `sessions` (see [`checked_views`]) whose views saw it
/// had it inside the masks in at least `min_share` of them. A session's views look from where its
/// trajectory went, so what one never saw (under a desk's top next to a keyboard, where the revisit did not
/// look) another may have seen outside the masks: the office's keyboard kept 3.5 cm of desk on each side
/// with its last session's views alone. Pooled into one majority instead, a session that saw the object
/// from further away (a pixel of outline reach is more centimetres there) outvoted a closer one (the
/// tabletop's bottle on the cabinet grew 8 → 12 cm deep).
pub fn covered_by_sessions(
    centers: &[Vec3],
    observations: &[ViewObservation],
    sessions: &[Vec<usize>],
    archive: &ViewArchive,
    min_share: f32,
) -> Vec<bool> {
    by_sessions(centers, observations, sessions, archive, min_share, Evidence::Voted)
        .into_iter()
        .map(|(k, _)| k)
        .collect()
}

/// For each of `centers`, whether the masks of the `views` (indices into `observations`) that saw it had
/// it inside in at least `min_share` of them. A centre no checked view saw is kept: nothing speaks against
/// it (its voxel's votes brought it). Views the archive does not hold are left out.
pub fn covered_by_masks(
    centers: &[Vec3],
    observations: &[ViewObservation],
    views: &[usize],
    archive: &ViewArchive,
    min_share: f32,
) -> Vec<bool> {
    mask_counts(centers, observations, views, archive, Evidence::Voted)
        .into_iter()
        .map(|count| count.enough(min_share))
        .collect()
}

/// For each of `centers`, whether at least `min_seen` of the views of `sessions` saw it and every session
/// whose views saw it had it inside the masks in at least `min_share` of them: [`covered_by_sessions`] for
/// a point that nothing else puts in the instance (no vote brought it, or another instance owns it), where
/// being unseen says nothing for it. A view sees such a point only where it lies on the surface the view
/// measured (`best_view::surface_pixel`): one the surface hides proves nothing by falling in the mask.
/// `inside` says how far in the mask it must be.
pub fn seen_inside_by_sessions(
    centers: &[Vec3],
    observations: &[ViewObservation],
    sessions: &[Vec<usize>],
    archive: &ViewArchive,
    min_share: f32,
    min_seen: u32,
    inside: Inside,
) -> Vec<bool> {
    by_sessions(centers, observations, sessions, archive, min_share, Evidence::OnSurface(inside))
        .into_iter()
        .map(|(k, seen)| k && seen >= min_seen.max(1))
        .collect()
}

/// How far inside a mask [`seen_inside_by_sessions`] wants a point.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Inside {
    /// In the mask itself (a point nobody owns, `adopt`).
    Mask,
    /// In the mask and a pixel off its outline ([`inside_mask_interior`]; another instance's point).
    OffOutline,
}

/// What a view's mask must show of a point: the tests above.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Evidence {
    /// A point its voxel's votes brought: seen where not hidden ([`visible_pixel`]), inside within
    /// [`OUTLINE_REACH_PX`].
    Voted,
    /// A point nothing voted for, or another instance's: seen only on the measured surface
    /// ([`surface_pixel`]), as far inside the mask as [`Inside`] says, never with the outline reach: with
    /// it the living room's side table grew 25 cm to the wall behind it, a Gaussian a pixel past the
    /// outline at a time.
    OnSurface(Inside),
}

/// Per centre: whether every session whose views saw it had it inside the masks in at least `min_share`
/// of them, and how many views of all sessions saw it.
fn by_sessions(
    centers: &[Vec3],
    observations: &[ViewObservation],
    sessions: &[Vec<usize>],
    archive: &ViewArchive,
    min_share: f32,
    evidence: Evidence,
) -> Vec<(bool, u32)> {
    let mut verdicts = vec![(true, 0u32); centers.len()];
    for views in sessions {
        for ((k, seen), count) in verdicts.iter_mut().zip(mask_counts(centers, observations, views, archive, evidence))
        {
            *k &= count.enough(min_share);
            *seen += count.seen;
        }
    }
    verdicts
}

/// Of the views checked for one point: how many saw it, and how many of those had it inside the mask.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
struct MaskCount {
    seen: u32,
    inside: u32,
}

impl MaskCount {
    /// Inside in at least `min_share` of the views that saw it, or seen by none.
    fn enough(self, min_share: f32) -> bool {
        self.seen == 0 || self.inside as f32 >= min_share * self.seen as f32
    }
}

fn mask_counts(
    centers: &[Vec3],
    observations: &[ViewObservation],
    views: &[usize],
    archive: &ViewArchive,
    evidence: Evidence,
) -> Vec<MaskCount> {
    let mut counts = vec![MaskCount::default(); centers.len()];
    for &i in views {
        let observation = &observations[i];
        let Some(view) = archive.0.get(&observation.view) else {
            continue;
        };
        let camera_from_world = view.world_from_camera.inverse();
        for (count, &p) in counts.iter_mut().zip(centers) {
            let pixel = match evidence {
                Evidence::Voted => visible_pixel(p, &camera_from_world, view),
                Evidence::OnSurface(_) => surface_pixel(p, &camera_from_world, view),
            };
            if let Some((u, v)) = pixel {
                count.seen += 1;
                let inside = match evidence {
                    Evidence::Voted => near_mask(&observation.mask, u, v),
                    Evidence::OnSurface(Inside::Mask) => observation.mask.contains(u, v),
                    Evidence::OnSurface(Inside::OffOutline) => inside_mask_interior(&observation.mask, u, v),
                };
                count.inside += u32::from(inside);
            }
        }
    }
    counts
}

#[cfg(test)]
mod tests {
    use super::*;
    use dgsg_components::frame::Intrinsics;
    use dgsg_components::image::{DepthImage, MaskImage};
    use dgsg_components::keyframe::{ArchivedView, ViewKey};
    use glam::{Affine3A, Mat3};

    /// A camera at `eye` looking down −z of the world (its +z forward is world −z), 64 × 48 pixels.
    fn view_from_above(eye: Vec3, floor_depth: f32) -> ArchivedView {
        let intrinsics = Intrinsics { fx: 50.0, fy: 50.0, cx: 32.0, cy: 24.0, width: 64, height: 48 };
        // Camera x = world x, camera y = world −y, camera z = world −z.
        let rotation = Mat3::from_cols(Vec3::X, -Vec3::Y, -Vec3::Z);
        let world_from_camera = Affine3A::from_mat3_translation(rotation, eye);
        let depth = DepthImage::filled(64, 48, floor_depth);
        ArchivedView { world_from_camera, intrinsics, depth, depth_stride: 1, color_jpeg: Vec::new() }
    }

    fn observation(session: u32, frame: usize, view: &ArchivedView, mask: &MaskImage) -> ViewObservation {
        ViewObservation {
            view: ViewKey { session, frame },
            world_from_camera: view.world_from_camera,
            mask_pixels: mask.pixels.iter().filter(|&&m| m).count() as u32,
            image_pixels: 64 * 48,
            label: None,
            mask: MaskCrop::from_mask(mask, [0, 0, 64, 48]),
        }
    }

    /// Three views from a 1 m high camera over the floor, each with a mask over pixel columns 20..44 (world x
    /// −0.24..0.24 at 1 m).
    fn three_views_of_a_board() -> (Vec<ViewObservation>, ViewArchive) {
        let view = view_from_above(Vec3::new(0.0, 0.0, 1.0), 1.0);
        let mut mask = MaskImage::filled(64, 48, false);
        for y in 0..48 {
            for x in 20..44 {
                let i = mask.index(x, y);
                mask.pixels[i] = true;
            }
        }
        let mut archive = ViewArchive::default();
        let observations: Vec<ViewObservation> = (0..3)
            .map(|f| {
                let o = observation(0, f, &view, &mask);
                archive.0.insert(o.view, view.clone());
                o
            })
            .collect();
        (observations, archive)
    }

    #[test]
    fn gaussians_outside_the_masks_are_left_out_and_unseen_ones_kept() {
        let (observations, archive) = three_views_of_a_board();
        // At 1 m a pixel is 2 cm: the mask's last column, 43, spans x 0.22..0.24.
        let centers = [
            Vec3::new(0.0, 0.0, 0.05), // the object, inside the mask
            Vec3::new(0.4, 0.0, 0.0),  // the floor next to it: outside
            Vec3::new(0.25, 0.0, 0.0), // the floor one pixel past the outline: within the reach
            Vec3::new(0.31, 0.0, 0.0), // four pixels past it: outside
            Vec3::new(0.0, 0.0, -0.5), // under the floor: no view saw it, kept
            Vec3::new(5.0, 0.0, 0.0),  // outside the image: kept
        ];
        let sessions = checked_views(&observations, 0, 16);
        assert_eq!(sessions, vec![vec![0, 1, 2]]);
        let kept = covered_by_sessions(&centers, &observations, &sessions, &archive, 0.5);
        assert_eq!(kept, vec![true, false, true, false, true, true]);
    }

    #[test]
    fn a_point_nothing_votes_for_needs_views_that_saw_it_inside_the_masks() {
        let (observations, archive) = three_views_of_a_board();
        let centers = [
            Vec3::new(0.0, 0.0, 0.05), // inside the masks in all three views
            Vec3::new(0.4, 0.0, 0.0),  // outside
            Vec3::new(0.0, 0.0, -0.5), // under the floor: no view saw it
            Vec3::new(5.0, 0.0, 0.0),  // outside the image
            Vec3::new(0.25, 0.0, 0.0), // one pixel past the outline: no reach for it
            Vec3::new(0.0, 0.0, 0.5),  // inside the masks, but half a metre before the measured floor
        ];
        let sessions = checked_views(&observations, 0, 16);
        let taken = |min_seen| {
            seen_inside_by_sessions(&centers, &observations, &sessions, &archive, 0.5, min_seen, Inside::Mask)
        };
        let only_the_object = vec![true, false, false, false, false, false];
        assert_eq!(taken(2), only_the_object);
        assert_eq!(taken(3), only_the_object);
        // More views than there are: nothing is taken.
        assert_eq!(taken(4), vec![false; 6]);
        // The voted test keeps what no view saw, reaches a pixel past the outline and takes what is in front
        // of the measured surface.
        assert_eq!(
            covered_by_sessions(&centers, &observations, &sessions, &archive, 0.5),
            vec![true, false, true, true, true, true]
        );
    }

    #[test]
    fn another_instances_point_needs_the_mask_a_pixel_inside_its_outline() {
        let (observations, archive) = three_views_of_a_board();
        // On the floor the views measured; the mask's columns are 20..44, 2 cm each at 1 m.
        let centers = [
            Vec3::new(0.0, 0.0, 0.0),  // well inside
            Vec3::new(0.21, 0.0, 0.0), // column 42: its neighbour 43 is still in the mask
            Vec3::new(0.23, 0.0, 0.0), // column 43, the mask's last: on the outline
            Vec3::new(0.25, 0.0, 0.0), // column 44: outside
            Vec3::new(0.0, 0.0, -0.5), // under the floor: no view saw it
        ];
        let sessions = checked_views(&observations, 0, 16);
        assert_eq!(
            seen_inside_by_sessions(&centers, &observations, &sessions, &archive, 0.5, 1, Inside::OffOutline),
            vec![true, true, false, false, false]
        );
        // The unvoted test takes the outline's pixel.
        assert_eq!(
            seen_inside_by_sessions(&centers, &observations, &sessions, &archive, 0.5, 1, Inside::Mask),
            vec![true, true, true, false, false]
        );
    }

    #[test]
    fn the_views_checked_are_those_since_the_instance_was_placed_evenly_spaced() {
        let view = view_from_above(Vec3::new(0.0, 0.0, 1.0), 1.0);
        let mask = MaskImage::filled(64, 48, false);
        let mut observations: Vec<ViewObservation> = (0..4).map(|f| observation(0, f, &view, &mask)).collect();
        observations.extend((0..10).map(|f| observation(1, f, &view, &mask)));
        // Placed in session 1 (born there, or moved there): the views of session 0 show where it was.
        assert_eq!(checked_views(&observations, 1, 4), vec![vec![4, 7, 10, 13]]);
        // There since session 0: each session's views, evenly spaced over it.
        assert_eq!(checked_views(&observations, 0, 4), vec![vec![0, 1, 2, 3], vec![4, 7, 10, 13]]);
        assert_eq!(checked_views(&observations[..4], 0, 16), vec![vec![0, 1, 2, 3]]);
        assert!(checked_views(&observations[..4], 1, 16).is_empty());
        assert!(checked_views(&[], 0, 4).is_empty());
    }

    #[test]
    fn every_session_that_saw_a_gaussian_must_have_it_inside_its_masks() {
        // Session 0 looks from 1 m above the origin with a mask over columns 20..44 (x −0.24..0.24); session 1
        // from above x = 2 m, whose image reaches x 1.36..2.64 (nothing of the object), with a mask over its
        // columns 0..12 (x 1.36..1.6).
        let near = view_from_above(Vec3::new(0.0, 0.0, 1.0), 1.0);
        let aside = view_from_above(Vec3::new(2.0, 0.0, 1.0), 1.0);
        let columns = |from: u32, to: u32| {
            let mut mask = MaskImage::filled(64, 48, false);
            for y in 0..48 {
                for x in from..to {
                    let i = mask.index(x, y);
                    mask.pixels[i] = true;
                }
            }
            mask
        };
        let (mask_near, mask_aside) = (columns(20, 44), columns(0, 12));
        let mut archive = ViewArchive::default();
        let mut observations = Vec::new();
        for f in 0..3 {
            let o = observation(0, f, &near, &mask_near);
            archive.0.insert(o.view, near.clone());
            observations.push(o);
        }
        for f in 0..3 {
            let o = observation(1, f, &aside, &mask_aside);
            archive.0.insert(o.view, aside.clone());
            observations.push(o);
        }
        let centers = [
            Vec3::new(0.0, 0.0, 0.0), // inside session 0's masks, outside session 1's image: kept
            Vec3::new(1.4, 0.0, 0.0), // outside session 0's image, inside session 1's masks: kept
            Vec3::new(2.0, 0.0, 0.0), // outside session 0's image, outside session 1's masks: left out
            Vec3::new(0.0, 0.5, 0.0), // outside session 0's image (y 0.48 is its edge), outside session 1's: kept
            Vec3::new(0.3, 0.0, 0.0), // outside session 0's masks, outside session 1's image: left out
        ];
        let sessions = checked_views(&observations, 0, 16);
        assert_eq!(sessions.len(), 2);
        assert_eq!(
            covered_by_sessions(&centers, &observations, &sessions, &archive, 0.5),
            vec![true, true, false, true, false]
        );
        // One session that saw a centre outside its masks decides even where all views pooled would not:
        // x = 1.4 is inside session 1's masks in 3 views and, seen by 2 more views of session 0 looking
        // further along, outside of those.
        let wide = view_from_above(Vec3::new(0.7, 0.0, 2.0), 2.0);
        for f in 3..5 {
            let o = observation(0, f, &wide, &MaskImage::filled(64, 48, false));
            archive.0.insert(o.view, wide.clone());
            observations.push(o);
        }
        let sessions = checked_views(&observations, 0, 16);
        assert_eq!(covered_by_sessions(&centers[1..2], &observations, &sessions, &archive, 0.5), vec![false]);
    }
}
