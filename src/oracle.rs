//! The scenario oracle: a [`Perception`] backend that reads 2D instances off a frame's ground-truth
//! instance image and degrades them with seeded noise (missed detections, boundary erosion or dilation,
//! over-segmentation, merges with a neighbour, false positives, feature noise), and the matching
//! [`TextEncoder`], whose embedding the oracle's features live in.
//!
//! Noise is a pure function of (seed, frame index, frame timestamp, object id): replays are reproducible
//! and do not depend on which other frames were read. The timestamp is part of the key because frame
//! indices restart in every session (the generator gives each session its own time range).

use anyhow::Context;
use dgsg_components::backend::{BackendError, Perception, PerceptionBackend, TextEncoder, TextEncoderBackend};
use dgsg_components::frame::{Frame, Observation};
use dgsg_components::image::MaskImage;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;

use crate::scenario::rng::{SplitMix64, key, mix};
use crate::sequence::{GtRole, SceneGroundTruth};

/// The oracle's settings inside a sequence folder.
pub const PERCEPTION_FILE: &str = "perception.json";

/// Perception noise, from a scenario's `[perception]` table; written to `perception.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OracleNoise {
    /// Seed of the noise; by default the scenario's seed.
    pub seed: Option<u64>,
    /// Objects with fewer visible pixels are not detected.
    pub min_area: u32,
    /// Probability that a visible object is not detected in a frame.
    pub miss_rate: f32,
    /// Masks are eroded or dilated by a uniformly drawn radius in [−boundary_px, boundary_px] pixels.
    pub boundary_px: u32,
    /// Probability that a detection is split in two along a random line through its centroid.
    pub split_rate: f32,
    /// Probability that a detection absorbs the neighbour it shares the longest boundary with.
    pub merge_rate: f32,
    /// Mean number of spurious detections per frame (Poisson).
    pub false_positives_per_frame: f32,
    /// Norm of the Gaussian noise added to a feature before normalization (relative to the unit
    /// category direction; the cosine to the clean feature is then about 1/√(1 + σ²)).
    pub feature_noise: f32,
    /// Dimension of features and text embeddings.
    pub feature_dim: u32,
}

impl Default for OracleNoise {
    fn default() -> Self {
        // Moderate noise: a few percent of misses, splits and merges, one-pixel boundary jitter and a
        // false positive every five frames, enough to exercise association without swamping it.
        Self {
            seed: None,
            min_area: 50,
            miss_rate: 0.05,
            boundary_px: 1,
            split_rate: 0.03,
            merge_rate: 0.03,
            false_positives_per_frame: 0.2,
            feature_noise: 0.2,
            feature_dim: 128,
        }
    }
}

impl OracleNoise {
    /// Checks ranges; `field` prefixes the names in the message.
    pub fn validate(&self, field: &str) -> Result<(), String> {
        for (name, v) in
            [("miss_rate", self.miss_rate), ("split_rate", self.split_rate), ("merge_rate", self.merge_rate)]
        {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(format!("`{field}.{name}` is {v}, expected a probability in [0, 1]"));
            }
        }
        if !(self.false_positives_per_frame.is_finite() && (0.0..=20.0).contains(&self.false_positives_per_frame)) {
            return Err(format!(
                "`{field}.false_positives_per_frame` is {}, expected a mean in [0, 20]",
                self.false_positives_per_frame
            ));
        }
        if !(self.feature_noise.is_finite() && self.feature_noise >= 0.0) {
            return Err(format!("`{field}.feature_noise` is {}, expected a number ≥ 0", self.feature_noise));
        }
        if self.boundary_px > 16 {
            return Err(format!("`{field}.boundary_px` is {}, expected at most 16", self.boundary_px));
        }
        if !(8..=4096).contains(&self.feature_dim) {
            return Err(format!("`{field}.feature_dim` is {}, expected 8 to 4096", self.feature_dim));
        }
        Ok(())
    }
}

/// Keys the word vectors. Fixed, not per scenario, so that embeddings mean the same in every map.
const ENCODER_SEED: u64 = 0x0D65_5EED_7E47_0001;

/// Words that carry no category meaning.
const STOP_WORDS: [&str; 4] = ["the", "a", "an", "of"];

/// A deterministic text embedding: the normalized sum of one random unit vector per (stemmed) word. A
/// category always gives the same direction; names sharing words are partly similar ("coffee table" and
/// "table": cos = 1/√2); unrelated words are nearly orthogonal (cos ~ N(0, 1/dim)).
#[derive(Clone, Debug)]
pub struct OracleTextEncoder {
    dim: usize,
}

impl OracleTextEncoder {
    pub fn new(dim: usize) -> Self {
        Self { dim: dim.max(1) }
    }

    fn word_vector(&self, word: &str) -> Vec<f32> {
        let mut rng = SplitMix64::keyed(&[ENCODER_SEED, key(word), self.dim as u64]);
        let v: Vec<f32> = (0..self.dim).map(|_| rng.gaussian()).collect();
        normalized(v)
    }

    /// The embedding, or `None` for text without words.
    pub fn embed(&self, text: &str) -> Option<Vec<f32>> {
        let lower = text.to_lowercase();
        let words: Vec<String> = lower
            .split(|c: char| !c.is_alphanumeric())
            .filter(|w| !w.is_empty() && !STOP_WORDS.contains(w))
            .map(stem)
            .collect();
        if words.is_empty() {
            return None;
        }
        let mut sum = vec![0.0f32; self.dim];
        for w in &words {
            for (s, v) in sum.iter_mut().zip(self.word_vector(w)) {
                *s += v;
            }
        }
        Some(normalized(sum))
    }
}

/// Plural and singular forms share a stem: "mugs" → "mug", "shelves" → "shelf", "boxes" → "box".
fn stem(word: &str) -> String {
    let w = word;
    if w.len() > 4 && w.ends_with("ves") {
        return format!("{}f", &w[..w.len() - 3]);
    }
    if w.len() > 4 && w.ends_with("ies") {
        return format!("{}y", &w[..w.len() - 3]);
    }
    for suffix in ["ches", "shes", "sses", "xes", "zes"] {
        if w.len() > suffix.len() + 1 && w.ends_with(suffix) {
            return w[..w.len() - 2].to_string();
        }
    }
    if w.len() > 3 && w.ends_with('s') && !w.ends_with("ss") && !w.ends_with("us") {
        return w[..w.len() - 1].to_string();
    }
    w.to_string()
}

fn normalized(mut v: Vec<f32>) -> Vec<f32> {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if n > 0.0 {
        v.iter_mut().for_each(|x| *x /= n);
    }
    v
}

impl TextEncoder for OracleTextEncoder {
    fn name(&self) -> &str {
        "oracle-text"
    }

    fn dim(&self) -> usize {
        self.dim
    }

    fn encode(&self, text: &str) -> Result<Vec<f32>, BackendError> {
        self.embed(text).ok_or_else(|| BackendError::Failed {
            backend: "oracle-text".into(),
            message: format!("`{text}` has no words to embed"),
        })
    }
}

/// What the oracle did so far, for diagnostics and tests.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct OracleStats {
    pub frames: u64,
    /// Objects visible with at least `min_area` pixels.
    pub visible: u64,
    pub missed: u64,
    /// Detections that absorbed a neighbour.
    pub merged: u64,
    pub split: u64,
    /// Detections that erosion shrank below `min_area`, dropped.
    pub eroded_away: u64,
    pub false_positives: u64,
    pub detections: u64,
}

#[derive(Clone, Copy)]
struct Region {
    area: u32,
    bbox: [u32; 4],
}

/// The oracle perception backend.
pub struct OraclePerception {
    noise: OracleNoise,
    seed: u64,
    categories: HashMap<u16, String>,
    structure: BTreeSet<u16>,
    /// Categories false positives are drawn from.
    vocabulary: Vec<String>,
    encoder: OracleTextEncoder,
    features: HashMap<String, Vec<f32>>,
    stats: OracleStats,
    /// The categories of structure ids (walls, floor, ceiling), for the image encoder: a crop showing the
    /// wall behind a removed object reads as "wall".
    structure_categories: HashMap<u16, String>,
}

impl OraclePerception {
    /// `categories`: the category of every object id; `structure`: ids never detected (walls, floor,
    /// ceiling). Ids in neither get the category `object<id>`.
    pub fn new(noise: OracleNoise, categories: HashMap<u16, String>, structure: BTreeSet<u16>) -> Self {
        let seed = noise.seed.unwrap_or(0);
        let mut vocabulary: Vec<String> = categories.values().cloned().collect();
        vocabulary.sort();
        vocabulary.dedup();
        let encoder = OracleTextEncoder::new(noise.feature_dim as usize);
        Self {
            noise,
            seed,
            categories,
            structure,
            vocabulary,
            encoder,
            features: HashMap::new(),
            stats: OracleStats::default(),
            structure_categories: HashMap::new(),
        }
    }

    /// The oracle for a generated scene: categories and structure from its ground truth.
    pub fn from_scene(noise: OracleNoise, scene: &SceneGroundTruth) -> Self {
        let mut categories = HashMap::new();
        let mut structure = BTreeSet::new();
        let mut structure_categories = HashMap::new();
        for o in &scene.objects {
            let Ok(id) = u16::try_from(o.id) else { continue };
            if o.role == GtRole::Structure {
                structure.insert(id);
                structure_categories.insert(id, o.category.clone());
            } else {
                categories.insert(id, o.category.clone());
            }
        }
        Self { structure_categories, ..Self::new(noise, categories, structure) }
    }

    /// The image-crop encoder that goes with this oracle: what a crop of a recorded frame shows, read off the
    /// frame's ground-truth ids, in the text encoder's space.
    pub fn image_encoder(&self) -> OracleImageEncoder {
        let mut categories = self.categories.clone();
        for &id in &self.structure {
            let name = self.structure_categories.get(&id).cloned().unwrap_or_else(|| "structure".to_string());
            categories.insert(id, name);
        }
        OracleImageEncoder { categories, encoder: self.encoder.clone() }
    }

    pub fn text_encoder(&self) -> OracleTextEncoder {
        self.encoder.clone()
    }

    pub fn noise(&self) -> &OracleNoise {
        &self.noise
    }

    pub fn stats(&self) -> &OracleStats {
        &self.stats
    }

    fn category(&self, id: u16) -> String {
        self.categories.get(&id).cloned().unwrap_or_else(|| format!("object{id}"))
    }

    fn clean_feature(&mut self, category: &str) -> Vec<f32> {
        if let Some(f) = self.features.get(category) {
            return f.clone();
        }
        let f = self.encoder.embed(category).unwrap_or_else(|| vec![0.0; self.encoder.dim]);
        self.features.insert(category.to_string(), f.clone());
        f
    }

    fn noisy_feature(&mut self, category: &str, rng: &mut SplitMix64) -> Vec<f32> {
        let clean = self.clean_feature(category);
        // Per-component σ/√dim gives a noise vector of norm ≈ σ.
        let sigma = self.noise.feature_noise / (clean.len() as f32).sqrt();
        normalized(clean.iter().map(|c| c + sigma * rng.gaussian()).collect())
    }
}

/// The oracle's image-crop encoder: the feature of a crop of a recorded frame is the mean of the clean
/// category features of the ground-truth ids under its mask, weighted by their pixels, normalized; so a crop
/// of a mug reads as "mug" (cosine ≈ 1 with the mug's fused feature) and a crop of the table where the mug
/// was reads as "table" (cosine ≈ 0). A render has no ground truth: the oracle cannot read it and says so
/// (`Ok(None)`), and change detection then takes the instance's fused feature for its rendered crop, which
/// is what a render of the instance shows.
#[derive(Clone, Debug)]
pub struct OracleImageEncoder {
    categories: HashMap<u16, String>,
    encoder: OracleTextEncoder,
}

impl dgsg_components::backend::ImageEncoder for OracleImageEncoder {
    fn name(&self) -> &str {
        "oracle-image"
    }

    fn encode_crop(&self, crop: &dgsg_components::backend::ImageCrop) -> Result<Option<Vec<f32>>, BackendError> {
        let Some(labels) = crop.labels else { return Ok(None) };
        if labels.len() != crop.mask.len() {
            return Err(BackendError::Failed {
                backend: "oracle-image".into(),
                message: format!("crop has {} labels for {} mask pixels", labels.len(), crop.mask.len()),
            });
        }
        let mut counts: BTreeMap<u16, u32> = BTreeMap::new();
        for (&id, &inside) in labels.iter().zip(crop.mask) {
            if inside && id != 0 {
                *counts.entry(id).or_insert(0) += 1;
            }
        }
        if counts.is_empty() {
            return Ok(None);
        }
        let mut sum = vec![0.0f32; self.encoder.dim];
        for (id, n) in counts {
            let category = self.categories.get(&id).cloned().unwrap_or_else(|| format!("object{id}"));
            let Some(feature) = self.encoder.embed(&category) else { continue };
            for (s, f) in sum.iter_mut().zip(feature) {
                *s += n as f32 * f;
            }
        }
        Ok(Some(normalized(sum)))
    }
}

/// Dilates (r > 0) or erodes (r < 0) a mask with a (2|r| + 1)² square, separably. Pixels outside the image
/// are ignored rather than treated as background, so objects cut by the border do not erode there.
fn morph(mask: &MaskImage, bbox: [u32; 4], r: i32) -> MaskImage {
    if r == 0 {
        return mask.clone();
    }
    let (w, h) = (mask.width as i32, mask.height as i32);
    let radius = r.abs();
    let dilate = r > 0;
    // Only the box grown by the radius can change.
    let x0 = (bbox[0] as i32 - radius).max(0);
    let y0 = (bbox[1] as i32 - radius).max(0);
    let x1 = (bbox[2] as i32 + radius).min(w);
    let y1 = (bbox[3] as i32 + radius).min(h);
    let at = |m: &MaskImage, x: i32, y: i32| m.pixels[(y * w + x) as usize];
    let mut horizontal = mask.clone();
    for y in y0..y1 {
        for x in x0..x1 {
            let lo = (x - radius).max(0);
            let hi = (x + radius).min(w - 1);
            let v = if dilate { (lo..=hi).any(|xx| at(mask, xx, y)) } else { (lo..=hi).all(|xx| at(mask, xx, y)) };
            horizontal.pixels[(y * w + x) as usize] = v;
        }
    }
    let mut out = horizontal.clone();
    for y in y0..y1 {
        for x in x0..x1 {
            let lo = (y - radius).max(0);
            let hi = (y + radius).min(h - 1);
            let v = if dilate {
                (lo..=hi).any(|yy| at(&horizontal, x, yy))
            } else {
                (lo..=hi).all(|yy| at(&horizontal, x, yy))
            };
            out.pixels[(y * w + x) as usize] = v;
        }
    }
    out
}

impl Perception for OraclePerception {
    fn name(&self) -> &str {
        "oracle"
    }

    fn detect(&mut self, frame: &Frame) -> Result<Vec<Observation>, BackendError> {
        let labels = frame.gt_instances.as_ref().ok_or_else(|| BackendError::Failed {
            backend: "oracle".into(),
            message: format!("frame {} has no ground-truth instance image; the oracle needs one (a dgsg sequence with has_instances)", frame.index),
        })?;
        let (w, h) = (labels.width, labels.height);
        self.stats.frames += 1;
        let frame_key = mix(&[self.seed, frame.index as u64, frame.timestamp.to_bits()]);

        let mut regions: BTreeMap<u16, Region> = BTreeMap::new();
        for y in 0..h {
            for x in 0..w {
                let id = labels.pixels[(y * w + x) as usize];
                if id == 0 || self.structure.contains(&id) {
                    continue;
                }
                let r = regions.entry(id).or_insert(Region { area: 0, bbox: [x, y, x + 1, y + 1] });
                r.area += 1;
                r.bbox = [r.bbox[0].min(x), r.bbox[1].min(y), r.bbox[2].max(x + 1), r.bbox[3].max(y + 1)];
            }
        }
        let min_area = self.noise.min_area.max(1);
        let mut rngs: BTreeMap<u16, SplitMix64> = BTreeMap::new();
        let mut kept: Vec<u16> = Vec::new();
        for (&id, region) in &regions {
            if region.area < min_area {
                continue;
            }
            self.stats.visible += 1;
            let mut rng = SplitMix64::keyed(&[frame_key, u64::from(id)]);
            if rng.chance(self.noise.miss_rate) {
                self.stats.missed += 1;
                continue;
            }
            rngs.insert(id, rng);
            kept.push(id);
        }

        // Shared boundary lengths between kept objects (4-neighbourhood).
        let kept_set: BTreeSet<u16> = kept.iter().copied().collect();
        let mut contact: BTreeMap<(u16, u16), u32> = BTreeMap::new();
        if self.noise.merge_rate > 0.0 {
            for y in 0..h {
                for x in 0..w {
                    let a = labels.pixels[(y * w + x) as usize];
                    if !kept_set.contains(&a) {
                        continue;
                    }
                    for (nx, ny) in [(x + 1, y), (x, y + 1)] {
                        if nx < w && ny < h {
                            let b = labels.pixels[(ny * w + nx) as usize];
                            if b != a && kept_set.contains(&b) {
                                *contact.entry((a.min(b), a.max(b))).or_insert(0) += 1;
                            }
                        }
                    }
                }
            }
        }

        // Groups of ids forming one detection: singletons, or an object and the neighbour it absorbed.
        let mut consumed: BTreeSet<u16> = BTreeSet::new();
        let mut groups: Vec<Vec<u16>> = Vec::new();
        for &id in &kept {
            if consumed.contains(&id) {
                continue;
            }
            consumed.insert(id);
            let rng = rngs.get_mut(&id).expect("every kept id has a stream");
            if rng.chance(self.noise.merge_rate) {
                let neighbour = contact
                    .iter()
                    .filter(|((a, b), _)| *a == id || *b == id)
                    .map(|((a, b), &n)| (if *a == id { *b } else { *a }, n))
                    .filter(|(other, _)| !consumed.contains(other))
                    .max_by_key(|&(other, n)| (n, std::cmp::Reverse(other)));
                if let Some((other, _)) = neighbour {
                    consumed.insert(other);
                    self.stats.merged += 1;
                    groups.push(vec![id, other]);
                    continue;
                }
            }
            groups.push(vec![id]);
        }

        let mut observations = Vec::new();
        for group in groups {
            let lead = *group
                .iter()
                .max_by_key(|id| (regions[id].area, std::cmp::Reverse(**id)))
                .expect("groups are non-empty");
            let mut rng = rngs.remove(&group[0]).expect("the group's first id has a stream");
            let mut mask = MaskImage::filled(w, h, false);
            let mut bbox = regions[&group[0]].bbox;
            for id in &group {
                let b = regions[id].bbox;
                bbox = [bbox[0].min(b[0]), bbox[1].min(b[1]), bbox[2].max(b[2]), bbox[3].max(b[3])];
                for y in b[1]..b[3] {
                    for x in b[0]..b[2] {
                        let i = (y * w + x) as usize;
                        if labels.pixels[i] == *id {
                            mask.pixels[i] = true;
                        }
                    }
                }
            }
            let b = self.noise.boundary_px as i32;
            let radius = rng.range_i32(-b, b);
            let mask = morph(&mask, bbox, radius);
            let Some((_, area)) = mask.extent() else {
                self.stats.eroded_away += 1;
                continue;
            };
            if area < min_area {
                self.stats.eroded_away += 1;
                continue;
            }
            let category = self.category(lead);
            let mut pieces = vec![mask];
            if rng.chance(self.noise.split_rate)
                && let Some((a, b)) = split(&pieces[0], rng.range_f32(0.0, std::f32::consts::PI), min_area.div_ceil(2))
            {
                self.stats.split += 1;
                pieces = vec![a, b];
            }
            for piece in pieces {
                let (bbox, area) = piece.extent().expect("pieces are non-empty");
                let feature = self.noisy_feature(&category, &mut rng);
                let score = 0.7 + 0.3 * rng.next_f32();
                observations.push(Observation {
                    bbox,
                    mask: piece,
                    area,
                    feature,
                    score,
                    label: Some(category.clone()),
                });
            }
        }

        let mut rng = SplitMix64::keyed(&[frame_key, key("false positives")]);
        let spurious = rng.poisson(self.noise.false_positives_per_frame);
        for _ in 0..spurious {
            // An ellipse 5–15 % of the image size anywhere in the frame, labelled as some scene category.
            let (cx, cy) = (rng.range_f32(0.0, w as f32), rng.range_f32(0.0, h as f32));
            let (ax, ay) = (rng.range_f32(0.05, 0.15) * w as f32, rng.range_f32(0.05, 0.15) * h as f32);
            let mut mask = MaskImage::filled(w, h, false);
            for y in 0..h {
                for x in 0..w {
                    let (dx, dy) = ((x as f32 + 0.5 - cx) / ax, (y as f32 + 0.5 - cy) / ay);
                    if dx * dx + dy * dy <= 1.0 {
                        mask.pixels[(y * w + x) as usize] = true;
                    }
                }
            }
            let Some((bbox, area)) = mask.extent() else { continue };
            let category = if self.vocabulary.is_empty() {
                "object".to_string()
            } else {
                self.vocabulary[rng.index(self.vocabulary.len())].clone()
            };
            let feature = self.noisy_feature(&category, &mut rng);
            let score = 0.3 + 0.3 * rng.next_f32();
            self.stats.false_positives += 1;
            observations.push(Observation { bbox, mask, area, feature, score, label: Some(category) });
        }
        self.stats.detections += observations.len() as u64;
        Ok(observations)
    }
}

/// Splits a mask along the line through its centroid at angle `angle`; `None` when a side would have
/// fewer than `min_part` pixels.
fn split(mask: &MaskImage, angle: f32, min_part: u32) -> Option<(MaskImage, MaskImage)> {
    let w = mask.width;
    let (mut sx, mut sy, mut n) = (0.0f64, 0.0f64, 0u32);
    for (i, &m) in mask.pixels.iter().enumerate() {
        if m {
            sx += (i as u32 % w) as f64;
            sy += (i as u32 / w) as f64;
            n += 1;
        }
    }
    if n == 0 {
        return None;
    }
    let (cx, cy) = ((sx / n as f64) as f32, (sy / n as f64) as f32);
    let (s, c) = angle.sin_cos();
    let mut a = MaskImage::filled(mask.width, mask.height, false);
    let mut b = a.clone();
    let (mut na, mut nb) = (0, 0);
    for (i, &m) in mask.pixels.iter().enumerate() {
        if !m {
            continue;
        }
        let (x, y) = ((i as u32 % w) as f32 - cx, (i as u32 / w) as f32 - cy);
        if x * c + y * s >= 0.0 {
            a.pixels[i] = true;
            na += 1;
        } else {
            b.pixels[i] = true;
            nb += 1;
        }
    }
    (na >= min_part && nb >= min_part).then_some((a, b))
}

/// The oracle for a sequence folder, or `None` when it holds no ground-truth instance images; an error
/// when its files are malformed.
pub fn try_oracle_for_sequence(dir: &Path) -> anyhow::Result<Option<OraclePerception>> {
    if !dir.join(crate::sequence::MANIFEST).is_file() {
        return Ok(None);
    }
    let manifest = crate::sources::native::read_manifest(dir)?;
    if !manifest.sessions.iter().any(|s| s.has_instances) {
        return Ok(None);
    }
    let perception_path = dir.join(PERCEPTION_FILE);
    let noise = if perception_path.is_file() {
        let text =
            dgsg_components::textfile::read_text_file(&perception_path, dgsg_components::textfile::MAX_DOCUMENT_BYTES)
                .with_context(|| format!("reading {}", perception_path.display()))?;
        let noise: OracleNoise =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", perception_path.display()))?;
        noise.validate("perception").map_err(|m| anyhow::anyhow!("{}: {m}", perception_path.display()))?;
        noise
    } else {
        OracleNoise::default()
    };
    let oracle = match &manifest.scene {
        Some(scene) => {
            let path = dir.join(scene);
            let text = dgsg_components::textfile::read_text_file(&path, dgsg_components::textfile::MAX_DOCUMENT_BYTES)
                .with_context(|| format!("reading {}", path.display()))?;
            let scene: SceneGroundTruth =
                serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
            OraclePerception::from_scene(noise, &scene)
        }
        None => OraclePerception::new(noise, HashMap::new(), BTreeSet::new()),
    };
    Ok(Some(oracle))
}

/// [`try_oracle_for_sequence`], with malformed files logged and treated as "no oracle".
pub fn oracle_for_sequence(dir: &Path) -> Option<OraclePerception> {
    match try_oracle_for_sequence(dir) {
        Ok(oracle) => oracle,
        Err(e) => {
            tracing::warn!("no oracle perception for {}: {e:#}", dir.display());
            None
        }
    }
}

/// Installs the oracle as the engine's perception and text encoder when the sequence has ground-truth
/// instances. `Ok(false)`: it has none, nothing was installed.
pub fn install_oracle(engine: &mut crate::engine::Engine, sequence_dir: &Path) -> anyhow::Result<bool> {
    let Some(oracle) = try_oracle_for_sequence(sequence_dir)? else {
        return Ok(false);
    };
    let encoder = oracle.text_encoder();
    engine.insert_resource(dgsg_components::backend::ImageEncoderBackend(Box::new(oracle.image_encoder())));
    engine.insert_resource(PerceptionBackend(Box::new(oracle)));
    engine.insert_resource(TextEncoderBackend(Box::new(encoder)));
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cos(a: &[f32], b: &[f32]) -> f32 {
        a.iter().zip(b).map(|(x, y)| x * y).sum()
    }

    #[test]
    fn embeddings_are_stable_unit_and_share_words() {
        let e = OracleTextEncoder::new(128);
        let table = e.embed("table").unwrap();
        assert_eq!(table, e.embed("The TABLE").unwrap());
        assert!((cos(&table, &table) - 1.0).abs() < 1e-5);
        let coffee_table = e.embed("coffee table").unwrap();
        assert!((cos(&table, &coffee_table) - std::f32::consts::FRAC_1_SQRT_2).abs() < 0.15);
        assert!(cos(&table, &e.embed("mug").unwrap()).abs() < 0.4);
        assert_eq!(e.embed("mugs").unwrap(), e.embed("mug").unwrap());
        assert_eq!(e.embed("shelves").unwrap(), e.embed("shelf").unwrap());
        assert!(e.embed(" , the ").is_none());
        assert!(e.encode("").is_err());
    }

    #[test]
    fn morphology_grows_and_shrinks_a_square() {
        let mut m = MaskImage::filled(20, 20, false);
        for y in 5..15 {
            for x in 5..15 {
                m.pixels[y * 20 + x] = true;
            }
        }
        let bbox = [5, 5, 15, 15];
        assert_eq!(morph(&m, bbox, 2).extent().unwrap(), ([3, 3, 17, 17], 196));
        assert_eq!(morph(&m, bbox, -1).extent().unwrap(), ([6, 6, 14, 14], 64));
        let (a, b) = split(&m, 0.3, 10).unwrap();
        assert_eq!(a.extent().unwrap().1 + b.extent().unwrap().1, 100);
    }
}
