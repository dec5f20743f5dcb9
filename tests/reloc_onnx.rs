//! The `onnx` coarse localizer end to end, through ONNX Runtime: scripts/make_test_models.py writes a
//! "colour-coded scene" model (world = A·rgb + b over 8×8 patches); the test ray-casts a box room with two boxes
//! in it whose colour at each point p is A⁻¹(p − b), runs the localizer on the frame and compares its pose with
//! the truth. Needs DGSG_PYTHON (with the onnx package) and ORT_DYLIB_PATH, which scripts/setup.sh provides and
//! scripts/test.sh sets; without them the tests that need a model say so and pass.

mod common;

use std::path::{Path, PathBuf};

use dgsg::components::config::OnnxLocalizerConfig;
use dgsg::components::frame::{Frame, Intrinsics};
use dgsg::components::image::{ColorImage, DepthImage};
use dgsg::components::keyframe::ViewArchive;
use dgsg::components::reloc::{CoarseLocalizer, CoarsePose, LocalizeRequest};
use dgsg::components::rng::SplitMix64;
use dgsg::onnx::onnx_localizer;
use glam::{Affine3A, Mat3, Quat, Vec3};

/// The models the script wrote, and the affine map they encode.
struct Models {
    _dir: tempfile::TempDir,
    color_from_world: Affine3A,
    scene: PathBuf,
    scene_fixed: PathBuf,
    malformed: PathBuf,
}

fn models() -> Option<Models> {
    let [python, _] = common::tools(["DGSG_PYTHON", "ORT_DYLIB_PATH"], "to run the ONNX models")?;
    let dir = common::make_test_models(&python);
    let spec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("scene.json")).unwrap()).unwrap();
    let number = |v: &serde_json::Value| v.as_f64().unwrap() as f32;
    let a: Vec<Vec<f32>> =
        spec["A"].as_array().unwrap().iter().map(|r| r.as_array().unwrap().iter().map(number).collect()).collect();
    let b: Vec<f32> = spec["b"].as_array().unwrap().iter().map(number).collect();
    assert_eq!(spec["stride"], 8);
    // world = A·rgb + b, A given row-major.
    let world_from_color = Affine3A::from_mat3_translation(
        Mat3::from_cols(
            Vec3::new(a[0][0], a[1][0], a[2][0]),
            Vec3::new(a[0][1], a[1][1], a[2][1]),
            Vec3::new(a[0][2], a[1][2], a[2][2]),
        ),
        Vec3::new(b[0], b[1], b[2]),
    );
    let file = |name: &str| dir.path().join(spec["models"][name].as_str().unwrap());
    Some(Models {
        color_from_world: world_from_color.inverse(),
        scene: file("scene"),
        scene_fixed: file("scene_fixed"),
        malformed: file("malformed"),
        _dir: dir,
    })
}

/// An axis-aligned box.
#[derive(Clone, Copy)]
struct Aabb {
    min: Vec3,
    max: Vec3,
}

/// The room of scripts/make_test_models.py (Z up, the floor at z = 0), and two boxes standing on its floor, so
/// that the frame sees walls, floor and box faces at several depths rather than one plane.
const ROOM: Aabb = Aabb { min: Vec3::new(-2.0, -2.5, 0.0), max: Vec3::new(2.0, 2.5, 2.6) };
const BOXES: [Aabb; 2] = [
    Aabb { min: Vec3::new(0.2, 0.8, 0.0), max: Vec3::new(1.0, 1.8, 0.8) },
    Aabb { min: Vec3::new(-1.5, 1.2, 0.0), max: Vec3::new(-0.8, 2.0, 0.5) },
];

/// Distance along `direction` from `origin` (inside the room) to the first surface: the room's walls from the
/// inside, the boxes from the outside (slab test).
fn cast(origin: Vec3, direction: Vec3) -> Option<f32> {
    let inverse = direction.recip();
    let exits = (ROOM.min - origin) * inverse;
    let exits_far = (ROOM.max - origin) * inverse;
    let mut nearest = exits.max(exits_far).min_element();
    for b in BOXES {
        let (t0, t1) = ((b.min - origin) * inverse, (b.max - origin) * inverse);
        let (enter, leave) = (t0.min(t1).max_element(), t0.max(t1).min_element());
        if enter > 0.0 && enter <= leave && enter < nearest {
            nearest = enter;
        }
    }
    (nearest.is_finite() && nearest > 0.0).then_some(nearest)
}

fn intrinsics() -> Intrinsics {
    // 320×240 (the scenarios' size) with a 63° horizontal field of view.
    Intrinsics { width: 320, height: 240, fx: 260.0, fy: 260.0, cx: 160.0, cy: 120.0 }
}

/// The camera: 1.4 m above the floor in the room's near half, looking along +y (OpenCV axes: x right = world x,
/// y down = world −z, z forward = world y), turned 20° to the left and 15° down, at the far wall and the boxes.
fn truth() -> Affine3A {
    let looking_along_y = Mat3::from_cols(Vec3::X, -Vec3::Z, Vec3::Y);
    let rotation =
        Mat3::from_rotation_z(20f32.to_radians()) * looking_along_y * Mat3::from_rotation_x(-15f32.to_radians());
    Affine3A::from_mat3_translation(rotation, Vec3::new(0.3, -1.6, 1.4))
}

/// The RGB-D frame the camera sees, colour = A⁻¹(p − b) at each surface point p (8-bit, as stored).
fn colour_coded_frame(color_from_world: &Affine3A) -> Frame {
    let k = intrinsics();
    let pose = truth();
    let origin = Vec3::from(pose.translation);
    let mut color = ColorImage::filled(k.width, k.height, [0; 3]);
    let mut depth = DepthImage::filled(k.width, k.height, 0.0);
    for y in 0..k.height {
        for x in 0..k.width {
            // The ray through the pixel's centre, scaled so that its camera z is 1: the cast distance is the depth.
            let ray = pose.transform_vector3(k.unproject(x as f32 + 0.5, y as f32 + 0.5, 1.0));
            let z = cast(origin, ray).expect("every ray from inside the room hits a wall");
            let rgb = color_from_world.transform_point3(origin + ray * z);
            assert!(rgb.min_element() >= 0.0 && rgb.max_element() <= 1.0, "colour {rgb} outside [0, 1]");
            let i = color.index(x, y);
            color.pixels[i] = (rgb * 255.0).round().to_array().map(|c| c as u8);
            depth.pixels[i] = z;
        }
    }
    Frame {
        index: 0,
        timestamp: 0.0,
        intrinsics: k,
        color,
        depth,
        world_from_camera: Some(pose),
        odometry_world_from_camera: None,
        gt_instances: None,
    }
}

fn config(model: &Path) -> OnnxLocalizerConfig {
    OnnxLocalizerConfig { model: Some(model.to_path_buf()), ..OnnxLocalizerConfig::default() }
}

fn localize(localizer: &mut dyn CoarseLocalizer, frame: &Frame) -> Option<CoarsePose> {
    let archive = ViewArchive::default();
    localizer.localize(&LocalizeRequest { frame, archive: &archive, session: 1, map: None }).expect("the model runs")
}

/// Translation (m) and rotation (°) between two poses.
fn pose_error(a: &Affine3A, b: &Affine3A) -> (f32, f32) {
    let translation = (Vec3::from(a.translation) - Vec3::from(b.translation)).length();
    // The angle from the relative rotation's quaternion, 2·atan2(|xyz|, |w|): acos of the trace loses
    // everything below about 0.02° in f32.
    let relative = Quat::from_mat3(&(Mat3::from(a.matrix3).transpose() * Mat3::from(b.matrix3)));
    (translation, (2.0 * relative.xyz().length().atan2(relative.w.abs())).to_degrees())
}

#[test]
fn the_colour_coded_room_is_localized_within_2_cm_and_1_degree() {
    let Some(models) = models() else { return };
    let frame = colour_coded_frame(&models.color_from_world);
    // The model at the frame's size (dynamic dims), and the fixed 160×120 one that the frame is resized for.
    for (model, cells) in [(&models.scene, 40 * 30), (&models.scene_fixed, 20 * 15)] {
        let mut localizer = onnx_localizer(&config(model)).unwrap();
        assert_eq!(localizer.name(), "onnx");
        let pose = localize(localizer.as_mut(), &frame).expect("a pose");
        let (t, r) = pose_error(&pose.world_from_camera, &truth());
        eprintln!(
            "{}: off by {:.1} mm and {:.3}°, fitness {:.3} of {cells} cells",
            model.file_name().unwrap().to_string_lossy(),
            t * 1e3,
            r,
            pose.fitness
        );
        assert!(t < 0.02 && r < 1.0, "{}: off by {t} m and {r}°", model.display());
        // Every cell is an inlier, even where its patch straddles an edge: the mean of points seen through the
        // patch lies on neither surface but inside the patch's cone of rays, so it projects within the patch.
        assert!(pose.fitness > 0.9, "fitness {}", pose.fitness);
        assert!(pose.views.is_empty());
        // The same frame gives the same pose (seeded sampling).
        assert_eq!(localize(localizer.as_mut(), &frame), Some(pose));
    }
}

#[test]
fn frames_without_a_consistent_pose_give_none() {
    let Some(models) = models() else { return };
    let mut localizer = onnx_localizer(&config(&models.scene)).unwrap();
    let mut frame = colour_coded_frame(&models.color_from_world);
    // All black: every cell predicts the same point b, so every minimal sample is degenerate.
    frame.color = ColorImage::filled(320, 240, [0; 3]);
    assert_eq!(localize(localizer.as_mut(), &frame), None);
    // A random colour per 8×8 patch: predictions scattered through the room with no pose behind them. A wrong
    // pose still explains its three samples and a few cells by chance, below the significance threshold.
    let mut rng = SplitMix64::new(17);
    let patches: Vec<[u8; 3]> = (0..40 * 30).map(|_| [0; 3].map(|_| rng.range_i32(8, 247) as u8)).collect();
    for y in 0..240u32 {
        for x in 0..320u32 {
            let i = frame.color.index(x, y);
            frame.color.pixels[i] = patches[(y / 8 * 40 + x / 8) as usize];
        }
    }
    assert_eq!(localize(localizer.as_mut(), &frame), None);
}

#[test]
fn a_missing_model_is_an_error_naming_the_key_and_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no_such_model.onnx");
    let message = onnx_localizer(&config(&missing)).err().expect("an error").to_string();
    assert!(message.contains("reloc.onnx.model") && message.contains(&missing.display().to_string()), "{message}");
}

#[test]
fn a_missing_runtime_is_an_error_naming_the_library_and_the_setup_script() {
    let dir = tempfile::tempdir().unwrap();
    // The runtime is loaded before the model is parsed, so any file stands in for the model.
    let model = dir.path().join("model.onnx");
    std::fs::write(&model, b"not read").unwrap();
    let runtime = dir.path().join("libonnxruntime.so.1.31.1");
    let config = OnnxLocalizerConfig { runtime: Some(runtime.clone()), ..config(&model) };
    let message = format!("{:#}", onnx_localizer(&config).err().expect("an error"));
    assert!(message.contains(&runtime.display().to_string()) && message.contains("scripts/setup.sh"), "{message}");
}

#[test]
fn a_model_that_breaks_the_contract_is_an_error_naming_the_tensor_and_the_shape() {
    let Some(models) = models() else { return };
    let message = format!("{:#}", onnx_localizer(&config(&models.malformed)).err().expect("an error"));
    for part in [&models.malformed.display().to_string(), "`scene_coordinates`", "[1, 4,", "[1, 3, H/s, W/s]"] {
        assert!(message.contains(part), "{part:?} not in: {message}");
    }
}
