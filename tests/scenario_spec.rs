//! Scenario files: the committed scenarios meet the brief, and malformed files fail with errors that name
//! the file, the field and what was expected.

use dgsg::scenario::{self, Scenario};
use dgsg::sequence::{GtRole, SceneChange};
use std::collections::BTreeMap;
use std::path::Path;

fn committed(name: &str) -> Scenario {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios").join(format!("{name}.toml"));
    scenario::load(&path).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn committed_scenarios_have_enough_objects_categories_repeats_and_changes() {
    for name in ["living_room", "office", "tabletop"] {
        let s = committed(name);
        assert_eq!((s.intrinsics.width, s.intrinsics.height), (320, 240), "{name}");
        let mapping = &s.sessions[0];
        let mut categories: BTreeMap<&str, usize> = BTreeMap::new();
        for p in &mapping.placed {
            assert_ne!(s.objects[p.object].role, GtRole::Structure);
            *categories.entry(s.objects[p.object].category.as_str()).or_default() += 1;
        }
        assert!(mapping.placed.len() >= 15, "{name}: {} objects", mapping.placed.len());
        assert!(categories.len() >= 10, "{name}: {} categories", categories.len());
        assert!(categories.values().any(|&n| n >= 3), "{name}: no category three times: {categories:?}");
        assert!(categories.values().filter(|&&n| n >= 2).count() >= 2, "{name}: too few repeated categories");
        assert!(s.sessions.len() >= 2, "{name}: no revisit");
        for session in &s.sessions {
            assert!(
                (60..=120).contains(&session.poses.len()),
                "{name}/{}: {} frames",
                session.name,
                session.poses.len()
            );
        }
        let changes: Vec<&SceneChange> = s.sessions[1..].iter().flat_map(|r| &r.changes).collect();
        assert!(changes.iter().any(|c| matches!(c, SceneChange::Remove { .. })), "{name}: no removal");
        assert!(changes.iter().any(|c| matches!(c, SceneChange::Move { .. })), "{name}: no move");
        assert!(changes.iter().any(|c| matches!(c, SceneChange::Add { .. })), "{name}: no addition");
        assert!(s.sessions[1].odometry.is_some(), "{name}: revisits carry odometry");
    }
}

#[test]
fn changes_follow_the_scene_graph() {
    let s = committed("living_room");
    let id = |name: &str| s.objects.iter().find(|o| o.name == name).unwrap().id as u32;
    let evening = &s.sessions[1];
    let present =
        |session: &scenario::SessionPlan, name: &str| session.placed.iter().any(|p| s.objects[p.object].name == name);
    assert!(present(&s.sessions[0], "mug_1") && !present(evening, "mug_1"));
    assert!(!present(&s.sessions[0], "laptop") && present(evening, "laptop"));
    // book_2 moved from the bookshelf onto the coffee table: its parent changes, and the change records
    // where it went.
    let book = |session: &scenario::SessionPlan| {
        session.placed.iter().find(|p| s.objects[p.object].name == "book_2").unwrap().clone()
    };
    let (before, after) = (book(&s.sessions[0]), book(evening));
    let parent_name = |p: &dgsg::scenario::layout::PlacedObject| s.objects[p.parent.unwrap().0].name.clone();
    assert_eq!(parent_name(&before), "bookshelf");
    assert_eq!(parent_name(&after), "coffee_table");
    let moved = evening.changes.iter().find_map(|c| match c {
        SceneChange::Move { object, from, to } if *object == id("book_2") => Some((*from, *to)),
        _ => None,
    });
    let (from, to) = moved.expect("book_2's move is recorded");
    assert!((glam::Vec3::from(from) - before.aabb.center()).length() < 1e-5);
    assert!((glam::Vec3::from(to) - after.aabb.center()).length() < 1e-5);
    // Objects resting on the coffee table sit on its top.
    let table_top =
        s.sessions[0].placed.iter().find(|p| s.objects[p.object].name == "coffee_table").unwrap().aabb.max.z;
    assert!((after.aabb.min.z - table_top).abs() < 1e-5);
}

#[test]
fn moving_an_asset_moves_what_rests_on_it_and_removing_it_removes_them() {
    let text = tiny_with(
        "",
        r#"
[[revisit.change]]
move = "table"
position = [1.4, 1.2]

[[revisit.change]]
remove = "shelf"
"#,
    );
    let s = scenario::from_toml_str(&text, "t.toml").unwrap();
    let changes = &s.sessions[1].changes;
    let moved: Vec<u32> = changes
        .iter()
        .filter_map(|c| if let SceneChange::Move { object, .. } = c { Some(*object) } else { None })
        .collect();
    let removed: Vec<u32> = changes
        .iter()
        .filter_map(|c| if let SceneChange::Remove { object } = c { Some(*object) } else { None })
        .collect();
    let id = |name: &str| s.objects.iter().find(|o| o.name == name).unwrap().id as u32;
    assert_eq!(moved, vec![id("table"), id("mug_1"), id("mug_2")]);
    assert_eq!(removed, vec![id("shelf"), id("book")]);
    let mug = s.sessions[1].placed.iter().find(|p| s.objects[p.object].name == "mug_1").unwrap();
    let table = s.sessions[1].placed.iter().find(|p| s.objects[p.object].name == "table").unwrap();
    assert!((mug.aabb.min.z - table.aabb.max.z).abs() < 1e-5);
    assert!(mug.aabb.min.x > table.aabb.min.x && mug.aabb.max.x < table.aabb.max.x);
}

/// The tiny scenario without its revisit changes, with `objects` appended to the object list and
/// `changes` to the revisit.
fn tiny_with(objects: &str, changes: &str) -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/tiny.toml");
    let text = std::fs::read_to_string(path).unwrap();
    let cut = text.find("[[revisit.change]]").unwrap();
    let perception = text.find("[perception]").unwrap();
    let (head, tail) = (&text[..cut], &text[perception..]);
    let first_object = head.find("[[object]]").unwrap();
    format!("{}{objects}\n{}{changes}\n{tail}", &head[..first_object], &head[first_object..])
}

fn error_of(text: &str) -> String {
    match scenario::from_toml_str(text, "scenarios/broken.toml") {
        Ok(_) => panic!("accepted:\n{text}"),
        Err(e) => e.to_string(),
    }
}

fn assert_names(error: &str, parts: &[&str]) {
    assert!(error.contains("scenarios/broken.toml"), "no file in: {error}");
    for p in parts {
        assert!(error.contains(p), "`{p}` missing in: {error}");
    }
}

#[test]
fn typos_and_wrong_types_are_named() {
    let base = tiny_with("", "");
    let e = error_of(
        &base.replace("material = { color = [0.80, 0.15, 0.12] }", "material = { colr = [0.80, 0.15, 0.12] }"),
    );
    assert_names(&e, &["colr"]);
    let e = error_of(&base.replace("shape = \"cylinder\"", "shape = \"cylindre\""));
    assert_names(&e, &["cylindre", "cylinder"]);
    let e = error_of(&base.replace("size = [0.09, 0.09, 0.11]", "size = \"small\""));
    assert_names(&e, &["size"]);
    let e = error_of(&base.replace("frames = 10", "frames = 10\nspeed = 2"));
    assert_names(&e, &["speed"]);
    let e = error_of(&base.replace("role = \"asset\"", "role = \"furniture\""));
    assert_names(&e, &["furniture", "asset"]);
}

#[test]
fn placements_are_checked() {
    let base = tiny_with("", "");
    let e = error_of(&base.replace("on = \"table\"\noffset = [-0.25, 0.05]", "on = \"desk\"\noffset = [-0.25, 0.05]"));
    assert_names(&e, &["object[1] (mug_1).on", "desk"]);
    let e = error_of(&base.replace("on = \"table\"\noffset = [-0.25, 0.05]", "on = \"box\""));
    assert_names(&e, &["mug_1", "box", "asset"]);
    let e = error_of(&base.replace("on = \"table\"\noffset = [-0.25, 0.05]", "in = \"table\""));
    assert_names(&e, &["mug_1", "compartment"]);
    let e = error_of(&base.replace("level = 1", "level = 5"));
    assert_names(&e, &["object[4] (book).in", "level", "0 to 2"]);
    let e = error_of(&base.replace("offset = [-0.25, 0.05]", "offset = [0.9, 0.05]"));
    assert_names(&e, &["mug_1", "offset", "off the top"]);
    let e = error_of(&base.replace("position = [2.5, 2.4]", "position = [2.9, 2.4]"));
    assert_names(&e, &["object[6] (box).position", "outside the room"]);
    let e = error_of(&base.replace("position = [2.5, 2.4]", "position = [2.5, 2.4]\non = \"table\""));
    assert_names(&e, &["box", "more than one"]);
    let e = error_of(&base.replace("position = [2.5, 2.4]\n", ""));
    assert_names(&e, &["box", "needs a placement"]);
    let e = error_of(&base.replace("size = [0.05, 0.2, 0.26]", "size = [0.05, 0.2, 0.6]"));
    assert_names(&e, &["book", "tall"]);
    let e = error_of(&base.replace("category = \"box\"", "category = \"Box\""));
    assert_names(&e, &["object[6] (box).category", "lower-case"]);
    let e = error_of(&base.replace("category = \"box\"", "category = \"box on wheels\""));
    assert_names(&e, &["category", "\"on\""]);
    let e = error_of(&base.replace("name = \"box\"", "name = \"chair\""));
    assert_names(&e, &["chair", "already used"]);
    let e = error_of(
        &base.replace("material = { color = [0.30, 0.22, 0.16] }", "material = { color = [1.5, 0.22, 0.16] }"),
    );
    assert_names(&e, &["object[5] (chair).material.color", "[0, 1]"]);
}

#[test]
fn changes_are_checked() {
    let e = error_of(&tiny_with("", "[[revisit.change]]\nremove = \"lamp\"\n"));
    assert_names(&e, &["revisit[0] (revisit).change[0].remove", "lamp"]);
    let e = error_of(&tiny_with("", "[[revisit.change]]\nremove = \"box\"\nmove = \"chair\"\n"));
    assert_names(&e, &["change[0]", "exactly one"]);
    let e = error_of(&tiny_with("", "[[revisit.change]]\nmove = \"box\"\n"));
    assert_names(&e, &["change[0]", "needs a placement"]);
    let e = error_of(&tiny_with("", "[[revisit.change]]\nremove = \"box\"\nposition = [1.0, 1.0]\n"));
    assert_names(&e, &["change[0]", "belong to `move`"]);
    let e = error_of(&tiny_with(
        "",
        "[[revisit.change]]\nremove = \"mug_1\"\n\n[[revisit.change]]\nmove = \"mug_1\"\nposition = [1.0, 1.0]\n",
    ));
    assert_names(&e, &["change[1].move", "not in the scene"]);
    let e = error_of(&tiny_with(
        "",
        "[[revisit.change]]\nremove = \"table\"\n\n[[revisit.change]]\nmove = \"box\"\non = \"table\"\n",
    ));
    assert_names(&e, &["change[1]", "not in the scene"]);
}

#[test]
fn trajectories_are_checked() {
    let base = tiny_with("", "");
    let e =
        error_of(&base.replace("radius = 0.9\nheight = 1.4", "radius = 0.9\nheight = 1.4\npoints = [[1.0, 1.0, 1.0]]"));
    assert_names(&e, &["mapping.trajectory.points", "orbit"]);
    let e = error_of(&base.replace("radius = 0.9\nheight = 1.4", "radius = 2.0\nheight = 1.4"));
    assert_names(&e, &["mapping.trajectory", "frame 0", "outside the room"]);
    // A tight orbit under the table top, inside the table's bounds.
    let e = error_of(&base.replace("radius = 0.9\nheight = 1.4", "radius = 0.1\nheight = 0.5"));
    assert_names(&e, &["mapping.trajectory", "inside `"]);
    let e = error_of(&base.replace("frames = 10", "frames = 0"));
    assert_names(&e, &["mapping.trajectory.frames"]);
    let e = error_of(&base.replace("kind = \"orbit\"\nframes = 10", "kind = \"spiral\"\nframes = 10"));
    assert_names(&e, &["spiral"]);
}

#[test]
fn unreadable_files_are_named() {
    let e = scenario::load(Path::new("/nonexistent/dgsg/scene.toml")).err().unwrap().to_string();
    assert!(e.contains("/nonexistent/dgsg/scene.toml"), "{e}");
    let e = error_of("name = \"x\"\n[room]\nsize = [3.0, 3.0]\n");
    assert_names(&e, &["size"]);
}

#[test]
fn a_walk_stays_in_the_free_room_turns_smoothly_and_is_seeded() {
    let walk = |seed: u64| {
        let text = tiny_with("", "").replace(
            "kind = \"orbit\"\nframes = 6\ncenter = [1.5, 1.5]\nradius = 0.9\nheight = 1.3\nstart_deg = 60\nlook_at = [1.5, 1.5, 0.6]",
            &format!("kind = \"walk\"\nframes = 120\nseed = {seed}\nmargin = 0.4"),
        );
        assert!(text.contains("kind = \"walk\""));
        scenario::from_toml_str(&text, "walk.toml").unwrap_or_else(|e| panic!("{e}"))
    };
    let s = walk(3);
    let poses = &s.sessions[1].poses;
    assert_eq!(poses.len(), 120);
    let mut travelled = 0.0;
    for pair in poses.windows(2) {
        let (a, b) = (glam::Vec3::from(pair[0].translation), glam::Vec3::from(pair[1].translation));
        assert!(a.distance(b) <= 0.04 + 0.01, "steps of 4 cm (plus the bob)");
        travelled += a.distance(b);
        let (fa, fb) = (pair[0].transform_vector3(glam::Vec3::Z), pair[1].transform_vector3(glam::Vec3::Z));
        assert!(fa.angle_between(fb) <= 4f32.to_radians() + 1e-4, "{}", fa.angle_between(fb).to_degrees());
    }
    assert!(travelled > 1.0, "{travelled}");
    for p in poses {
        let eye = glam::Vec3::from(p.translation);
        assert!(eye.x >= 0.4 && eye.y >= 0.4 && eye.x <= 2.6 && eye.y <= 2.6, "{eye}");
        for placed in &s.sessions[1].placed {
            let b = placed.aabb;
            let tall = b.max.z > 0.3;
            let inside =
                eye.x > b.min.x - 0.2 && eye.x < b.max.x + 0.2 && eye.y > b.min.y - 0.2 && eye.y < b.max.y + 0.2;
            assert!(!(tall && inside), "{eye} within 20 cm of {}", s.objects[placed.object].name);
        }
    }
    assert_eq!(walk(3).sessions[1].poses, *poses);
    assert_ne!(walk(4).sessions[1].poses, *poses);
}

#[test]
fn infinite_and_nan_numbers_are_refused_with_their_field_path() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/tiny.toml");
    let tiny = std::fs::read_to_string(path).unwrap();
    let cases = [
        ("look_at = [1.5, 1.6, 0.6]", "look_at = [nan, 1.6, 0.6]", "mapping.trajectory.look_at[0]"),
        ("center = [1.5, 1.5]\nradius = 0.9", "center = [1.5, inf]\nradius = 0.9", "trajectory.center[1]"),
        ("position = [2.5, 2.4]", "position = [-inf, 2.4]", "object[6] (box).position[0]"),
        ("offset = [-0.25, 0.05]", "offset = [-0.25, nan]", "object[1] (mug_1).offset[1]"),
        ("position = [2.4, 0.6]", "position = [2.4, inf]", "revisit[0] (revisit).change[1].position[1]"),
        ("offset = [0.2, 0.1]", "offset = [nan, 0.1]", "change[2].add.offset[0]"),
        ("offset = [0.2, -0.1, 0.0]", "offset = [0.2, -0.1, inf]", "revisit[0] (revisit).odometry.offset[2]"),
        ("fov_y_deg = 60", "fov_y_deg = 60\nfx = inf", "camera.fx"),
        ("miss_rate = 0.05", "miss_rate = nan", "perception.miss_rate"),
    ];
    for (from, to, field) in cases {
        assert!(tiny.contains(from), "{from}");
        let e = error_of(&tiny.replacen(from, to, 1));
        assert_names(&e, &[field, "expected a finite number"]);
    }
}

/// Runs `f` on a thread and gives its result, or `None` when it has not returned within 10 s (it blocked).
fn within_10_s<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> Option<T> {
    let (sender, receiver) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = sender.send(f());
    });
    receiver.recv_timeout(std::time::Duration::from_secs(10)).ok()
}

#[test]
fn a_fifo_given_as_a_scenario_fails_at_once_instead_of_blocking() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("scenario.toml");
    let made = std::process::Command::new("mkfifo").arg(&fifo).status().unwrap();
    assert!(made.success());
    let file = fifo.clone();
    let loaded = within_10_s(move || scenario::load(&file).err().map(|e| format!("{:#}", anyhow::Error::new(e))));
    let e = loaded.expect("scenario::load blocked on a FIFO").expect("a FIFO is no scenario");
    assert!(e.contains("scenario.toml") && e.contains("FIFO"), "{e}");
    let (file, root) = (fifo.clone(), dir.path().join("cache"));
    let cached =
        within_10_s(move || scenario::cache::ensure_generated_in(&file, &root).err().map(|e| format!("{e:#}")));
    let e = cached.expect("the scenario cache blocked on a FIFO").expect("a FIFO is no scenario");
    assert!(e.contains("scenario.toml") && e.contains("FIFO"), "{e}");
}
