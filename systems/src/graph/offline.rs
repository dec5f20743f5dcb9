//! The offline captioner: the category perception gave the instance, a role from a category lexicon the
//! user can extend (`[graph.roles]`), and a caption built from the category, the mean colour and the size.

use dgsg_components::backend::{BackendError, CaptionRequest, Captioner, Description};
use dgsg_components::config::GraphConfig;
use dgsg_components::graph::Role;
use std::collections::HashMap;

/// Roles of common indoor categories, after the paper's definitions: Assets are floor-standing furniture
/// that supports or stores things, Standalone objects are rooted on their own (floor-standing non-furniture,
/// wall and ceiling fixtures), everything else is Ordinary.
const BUILT_IN_ROLES: &[(&str, Role)] = &[
    ("armchair", Role::Asset),
    ("bed", Role::Asset),
    ("bench", Role::Asset),
    ("bookcase", Role::Asset),
    ("bookshelf", Role::Asset),
    ("cabinet", Role::Asset),
    ("chair", Role::Asset),
    ("chest of drawers", Role::Asset),
    ("couch", Role::Asset),
    ("counter", Role::Asset),
    ("cupboard", Role::Asset),
    ("desk", Role::Asset),
    ("dresser", Role::Asset),
    ("nightstand", Role::Asset),
    ("shelf", Role::Asset),
    ("sideboard", Role::Asset),
    ("sofa", Role::Asset),
    ("stand", Role::Asset),
    ("table", Role::Asset),
    ("wardrobe", Role::Asset),
    ("bin", Role::Standalone),
    ("blinds", Role::Standalone),
    ("carpet", Role::Standalone),
    ("ceiling light", Role::Standalone),
    ("clock", Role::Standalone),
    ("curtain", Role::Standalone),
    ("door", Role::Standalone),
    ("fan", Role::Standalone),
    ("floor lamp", Role::Standalone),
    ("mirror", Role::Standalone),
    ("painting", Role::Standalone),
    ("picture", Role::Standalone),
    ("plant", Role::Standalone),
    ("poster", Role::Standalone),
    ("radiator", Role::Standalone),
    ("refrigerator", Role::Standalone),
    ("rug", Role::Standalone),
    ("stool", Role::Standalone),
    ("trash bin", Role::Standalone),
    ("trash can", Role::Standalone),
    ("whiteboard", Role::Standalone),
    ("window", Role::Standalone),
    // Lamps are not Assets (the paper's rule); a lamp that is not a floor lamp usually stands on something.
    ("lamp", Role::Ordinary),
];

/// Category → role: the built-in lexicon overridden and extended by the configuration.
#[derive(Clone, Debug)]
pub struct RoleLexicon(HashMap<String, Role>);

impl RoleLexicon {
    pub fn new(config: &GraphConfig) -> Self {
        let mut roles: HashMap<String, Role> = BUILT_IN_ROLES.iter().map(|&(c, r)| (c.to_string(), r)).collect();
        for (category, &role) in &config.roles {
            roles.insert(normalize(category), role);
        }
        Self(roles)
    }

    /// The role of `category`: the whole phrase, else its last word ("coffee table" → table), else Ordinary.
    pub fn role(&self, category: &str) -> Role {
        self.known_role(category).unwrap_or(Role::Ordinary)
    }

    /// The lexicon's role of `category` (the whole phrase, else its last word), `None` when it does not list
    /// it.
    pub fn known_role(&self, category: &str) -> Option<Role> {
        let category = normalize(category);
        if let Some(&role) = self.0.get(&category) {
            return Some(role);
        }
        let head = category.rsplit(' ').next().unwrap_or_default();
        let singular = head.strip_suffix('s').unwrap_or(head);
        self.0.get(head).or_else(|| self.0.get(singular)).copied()
    }
}

fn normalize(category: &str) -> String {
    category.split_whitespace().collect::<Vec<_>>().join(" ").to_lowercase()
}

/// Named colours for captions (sRGB).
const COLOR_NAMES: &[(&str, [f32; 3])] = &[
    ("black", [0.05, 0.05, 0.05]),
    ("dark grey", [0.25, 0.25, 0.25]),
    ("grey", [0.5, 0.5, 0.5]),
    ("light grey", [0.75, 0.75, 0.75]),
    ("white", [0.95, 0.95, 0.95]),
    ("red", [0.8, 0.12, 0.12]),
    ("dark red", [0.45, 0.08, 0.08]),
    ("orange", [0.95, 0.55, 0.15]),
    ("yellow", [0.95, 0.85, 0.25]),
    ("beige", [0.85, 0.78, 0.62]),
    ("brown", [0.45, 0.3, 0.18]),
    ("dark brown", [0.25, 0.16, 0.1]),
    ("green", [0.2, 0.55, 0.2]),
    ("dark green", [0.1, 0.3, 0.1]),
    ("teal", [0.15, 0.5, 0.55]),
    ("blue", [0.2, 0.35, 0.8]),
    ("dark blue", [0.12, 0.18, 0.42]),
    ("light blue", [0.55, 0.7, 0.9]),
    ("purple", [0.5, 0.25, 0.6]),
    ("pink", [0.9, 0.5, 0.65]),
];

/// The nearest named colour. Distances are taken on gamma-encoded values with weights close to the eye's
/// sensitivity (green most, blue least), which is enough to name a colour.
pub fn color_name(rgb: [f32; 3]) -> &'static str {
    let weights = [0.3, 0.59, 0.11];
    COLOR_NAMES
        .iter()
        .min_by(|a, b| {
            let d = |c: &[f32; 3]| (0..3).map(|i| weights[i] * (c[i] - rgb[i]).powi(2)).sum::<f32>();
            d(&a.1).total_cmp(&d(&b.1))
        })
        .map(|(n, _)| *n)
        .unwrap_or("grey")
}

pub struct OfflineCaptioner {
    lexicon: RoleLexicon,
}

impl OfflineCaptioner {
    pub fn new(config: &GraphConfig) -> Self {
        Self { lexicon: RoleLexicon::new(config) }
    }

    /// The description without a model; never fails.
    pub fn description(&self, request: &CaptionRequest) -> Description {
        let category =
            request.perceived_category.map(normalize).filter(|c| !c.is_empty()).unwrap_or_else(|| "object".into());
        let [x, y, z] = request.size.map(|s| (s * 100.0).round() as i64);
        let caption = format!("a {} {category}, about {x} × {y} × {z} cm", color_name(request.mean_color));
        Description { role: self.lexicon.role(&category), caption, category, source: "offline".into() }
    }
}

impl Captioner for OfflineCaptioner {
    fn name(&self) -> &str {
        "offline"
    }

    fn uses_images(&self) -> bool {
        false
    }

    fn describe(&self, request: &CaptionRequest) -> Result<Description, BackendError> {
        Ok(self.description(request))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roles_follow_the_lexicon_its_head_word_and_the_config() {
        let mut config = GraphConfig::default();
        let lexicon = RoleLexicon::new(&config);
        assert_eq!(lexicon.role("coffee table"), Role::Asset);
        assert_eq!(lexicon.role("Office  Chair"), Role::Asset);
        assert_eq!(lexicon.role("floor lamp"), Role::Standalone);
        assert_eq!(lexicon.role("desk lamp"), Role::Ordinary);
        assert_eq!(lexicon.role("mug"), Role::Ordinary);
        assert_eq!(lexicon.role("kitchen cabinets"), Role::Asset);
        config.roles.insert("coat rack".into(), Role::Standalone);
        config.roles.insert("table".into(), Role::Ordinary);
        let lexicon = RoleLexicon::new(&config);
        assert_eq!(lexicon.role("coat rack"), Role::Standalone);
        assert_eq!(lexicon.role("dining table"), Role::Ordinary);
    }

    #[test]
    fn captions_name_colour_category_and_size() {
        let captioner = OfflineCaptioner::new(&GraphConfig::default());
        let request = CaptionRequest {
            instance_id: 3,
            perceived_category: Some("mug"),
            mean_color: [0.85, 0.15, 0.12],
            size: [0.1, 0.1, 0.12],
            masked_view: None,
        };
        let d = captioner.describe(&request).unwrap();
        assert_eq!(d.caption, "a red mug, about 10 × 10 × 12 cm");
        assert_eq!((d.category.as_str(), d.role), ("mug", Role::Ordinary));
        let unknown = CaptionRequest { perceived_category: None, ..request };
        assert_eq!(captioner.describe(&unknown).unwrap().category, "object");
    }
}
