//! The offline captioner: the category perception gave the instance, a role from a category lexicon the
//! user can extend (`[graph.roles]`), and a caption built from the category, the colour the best view
//! observed (named by hue, [`color_name`]) and the size.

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

/// Every name [`color_name`] gives, longest first so that a caption is searched for "dark grey" before
/// "grey".
pub const COLOR_NAMES: [&str; 22] = [
    "light blue",
    "light grey",
    "dark brown",
    "dark green",
    "dark blue",
    "dark grey",
    "dark red",
    "purple",
    "orange",
    "yellow",
    "black",
    "white",
    "beige",
    "brown",
    "green",
    "grey",
    "teal",
    "blue",
    "pink",
    "red",
    "olive",
    "navy",
];

/// The name of an sRGB colour in [0, 1], by hue, saturation and value (HSV). Shading scales a surface's
/// linear colour, which (sRGB being close to a power law) scales its sRGB channels alike: hue and saturation
/// stay, only the value drops. So the hue decides the family and the value only "dark"/"light", and a blue
/// sofa in the shade is a dark blue one, not the dark grey a nearest-colour rule on RGB distance gives it.
pub fn color_name(rgb: [f32; 3]) -> &'static str {
    let [r, g, b] = rgb.map(|c| if c.is_finite() { c.clamp(0.0, 1.0) } else { 0.0 });
    let (max, min) = (r.max(g).max(b), r.min(g).min(b));
    let value = max;
    let saturation = if max > 0.0 { (max - min) / max } else { 0.0 };
    // Too dark for a hue to show: 0.12 is about sRGB 30 of 255.
    if value < 0.12 {
        return "black";
    }
    // Achromatic: below 0.2 saturation a grey surface under slightly tinted light, or JPEG chroma noise,
    // stays; dark colours need more saturation before their hue reads.
    if saturation < 0.2 || (value < 0.3 && saturation < 0.35) {
        // Rec. 709 weights on the sRGB values: enough to order greys.
        let luma = 0.2126 * r + 0.7152 * g + 0.0722 * b;
        return match luma {
            l if l < 0.15 => "black",
            l if l < 0.38 => "dark grey",
            l if l < 0.62 => "grey",
            l if l < 0.84 => "light grey",
            _ => "white",
        };
    }
    let hue = {
        let d = max - min;
        let h = if max == r {
            60.0 * ((g - b) / d).rem_euclid(6.0)
        } else if max == g {
            60.0 * ((b - r) / d + 2.0)
        } else {
            60.0 * ((r - g) / d + 4.0)
        };
        h.rem_euclid(360.0)
    };
    // Hue bands in degrees, at the midpoints between the usual anchors (red 0, orange 30, yellow 60,
    // green 120, teal 180, blue 225, purple 275, pink 320); browns and beige are dark and pale oranges and
    // yellows.
    match hue {
        h if !(15.0..345.0).contains(&h) => {
            if saturation < 0.55 && value > 0.7 {
                "pink"
            } else if value < 0.5 {
                "dark red"
            } else {
                "red"
            }
        }
        h if h < 45.0 => {
            // Pale and bright enough is beige even in the shade; orange must be vivid and bright, the rest
            // of the band is the browns of wood and leather.
            if saturation < 0.4 && value >= 0.55 {
                "beige"
            } else if saturation >= 0.6 && value >= 0.7 {
                "orange"
            } else if value < 0.35 {
                "dark brown"
            } else {
                "brown"
            }
        }
        h if h < 70.0 => {
            if value < 0.55 {
                "olive"
            } else if saturation < 0.4 {
                "beige"
            } else {
                "yellow"
            }
        }
        h if h < 160.0 => {
            if value < 0.4 {
                "dark green"
            } else {
                "green"
            }
        }
        h if h < 200.0 => "teal",
        h if h < 255.0 => {
            if value < 0.3 {
                "navy"
            } else if value < 0.5 {
                "dark blue"
            } else if saturation < 0.45 && value > 0.75 {
                "light blue"
            } else {
                "blue"
            }
        }
        h if h < 295.0 => "purple",
        _ => {
            if value > 0.6 {
                "pink"
            } else {
                "purple"
            }
        }
    }
}

/// The family of a colour name: the hue (or the grey) without "dark" or "light"; navy is a blue, olive a
/// yellow-green that counts as its own family. White and black are their own.
pub fn color_family(name: &str) -> &str {
    match name {
        "navy" => "blue",
        "dark brown" => "brown",
        other => other.strip_prefix("dark ").or_else(|| other.strip_prefix("light ")).unwrap_or(other),
    }
}

/// The colour names a caption mentions, as whole words, longest first ("dark grey", not also "grey").
pub fn colors_in(caption: &str) -> Vec<&'static str> {
    let mut text = format!(" {} ", caption.to_lowercase().replace(|c: char| !c.is_alphanumeric(), " "));
    let mut found = Vec::new();
    for name in COLOR_NAMES {
        let needle = format!(" {name} ");
        while let Some(at) = text.find(&needle) {
            found.push(name);
            // Blank it out so that its last word is not found again on its own.
            text.replace_range(at + 1..at + needle.len() - 1, &" ".repeat(name.len()));
        }
    }
    // Also "grey" spelt the American way.
    if text.contains(" gray ") {
        found.push("grey");
    }
    found
}

pub struct OfflineCaptioner {
    lexicon: RoleLexicon,
}

impl OfflineCaptioner {
    pub fn new(config: &GraphConfig) -> Self {
        Self { lexicon: RoleLexicon::new(config) }
    }

    /// Whether the role lexicon lists `category` (else the role comes from the map's geometry).
    pub fn knows(&self, category: &str) -> bool {
        self.lexicon.known_role(category).is_some()
    }

    /// The description without a model; never fails.
    pub fn description(&self, request: &CaptionRequest) -> Description {
        let category =
            request.perceived_category.map(normalize).filter(|c| !c.is_empty()).unwrap_or_else(|| "object".into());
        let [x, y, z] = request.size.map(|s| (s * 100.0).round() as i64);
        let color = color_name(request.color);
        // "an orange mug", "a red one": only orange starts with a vowel among the names.
        let article = if color.starts_with(['a', 'e', 'i', 'o', 'u']) { "an" } else { "a" };
        let caption = format!("{article} {color} {category}, about {x} × {y} × {z} cm");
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
    fn colours_are_named_by_hue_and_shading_keeps_the_family() {
        for (rgb, name) in [
            ([0.85, 0.15, 0.12], "red"),
            ([0.25, 0.38, 0.55], "blue"),
            ([0.20, 0.55, 0.60], "teal"),
            ([0.45, 0.30, 0.18], "brown"),
            ([0.85, 0.78, 0.62], "beige"),
            ([0.92, 0.80, 0.30], "yellow"),
            ([0.20, 0.55, 0.25], "green"),
            ([0.80, 0.35, 0.55], "pink"),
            ([0.95, 0.95, 0.92], "white"),
            ([0.06, 0.06, 0.08], "black"),
            ([0.50, 0.50, 0.52], "grey"),
        ] {
            assert_eq!(color_name(rgb), name, "{rgb:?}");
            // The same surface at 60 % of the light (a side face): linear ×0.6 is sRGB ×0.81.
            let shaded = rgb.map(|c| c * 0.6f32.powf(1.0 / 2.4));
            if !["white", "grey", "black"].contains(&name) {
                assert_eq!(color_family(color_name(shaded)), color_family(name), "{rgb:?} shaded");
            }
        }
        assert_eq!(color_name([f32::NAN, 0.5, 0.5]), color_name([0.0, 0.5, 0.5]));
    }

    #[test]
    fn captions_are_searched_for_colour_words() {
        assert_eq!(colors_in("A dark grey mug, about 10 cm"), vec!["dark grey"]);
        assert_eq!(colors_in("a red and white striped vase"), vec!["white", "red"]);
        assert_eq!(colors_in("a gray box"), vec!["grey"]);
        assert!(colors_in("a mug (reddish)").is_empty());
        assert_eq!(color_family("navy"), "blue");
        assert_eq!(color_family("light grey"), "grey");
    }

    #[test]
    fn captions_name_colour_category_and_size() {
        let captioner = OfflineCaptioner::new(&GraphConfig::default());
        let request = CaptionRequest {
            instance_id: 3,
            perceived_category: Some("mug"),
            color: [0.85, 0.15, 0.12],
            size: [0.1, 0.1, 0.12],
            masked_view: None,
        };
        let d = captioner.describe(&request).unwrap();
        assert_eq!(d.caption, "a red mug, about 10 × 10 × 12 cm");
        let orange = CaptionRequest { color: [0.95, 0.55, 0.15], ..request };
        assert!(captioner.describe(&orange).unwrap().caption.starts_with("an orange mug"));
        assert_eq!((d.category.as_str(), d.role), ("mug", Role::Ordinary));
        let unknown = CaptionRequest { perceived_category: None, ..request };
        assert_eq!(captioner.describe(&unknown).unwrap().category, "object");
    }
}
