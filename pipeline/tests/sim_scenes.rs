//! Pipeline behaviour on rendered scenes with ground truth (paper 2.2–2.5).

use stereonav_pipeline::camera::MountJson;
use stereonav_pipeline::ground::{FloorModelKind, Verdict};
use stereonav_pipeline::plan::Plan;
use stereonav_pipeline::segment::ClusterKind;
use stereonav_pipeline::{FrameReport, Pipeline, PipelineConfig};
use stereonav_sim::{BoxSpec, DropSpec, FlatSpec, PatchSpec, Scene, WallSpec, render, scenes};

type TestResult = Result<(), Box<dyn std::error::Error>>;

fn run(scene: &Scene, config: &PipelineConfig) -> Result<FrameReport, Box<dyn std::error::Error>> {
    let r = render(scene)?;
    let mut p = Pipeline::new(&scene.camera_model()?, config)?;
    Ok(p.process(&r.left, &r.right)?.report())
}

/// The path of one frame of `scene` to `goal`.
fn run_to(scene: &Scene, goal: [f64; 2]) -> Result<Plan, Box<dyn std::error::Error>> {
    let r = render(scene)?;
    let mut p = Pipeline::new(&scene.camera_model()?, &PipelineConfig::default())?;
    let frame = p.process_to(&r.left, &r.right, Some(goal))?;
    Ok(frame.path.ok_or("a path")?)
}

fn assert_mount(report: &FrameReport, truth: &MountJson) {
    let c = &report.calibration;
    assert!(c.accepted, "rejected: {:?}", c.reason);
    let (p, h, r) = (
        c.pitch_deg.unwrap_or(f64::NAN),
        c.height_m.unwrap_or(f64::NAN),
        c.roll_deg.unwrap_or(f64::NAN),
    );
    assert!(
        (p - truth.pitch_deg).abs() < 0.5,
        "pitch {p} vs {}",
        truth.pitch_deg
    );
    assert!(
        (h - truth.height_m).abs() < 0.01,
        "height {h} vs {}",
        truth.height_m
    );
    assert!(
        (r - truth.roll_deg).abs() < 1.0,
        "roll {r} vs {}",
        truth.roll_deg
    );
}

fn box_at(x: f64, y: f64, size: [f64; 3]) -> BoxSpec {
    BoxSpec {
        center: [x, y],
        size,
        yaw_deg: 0.0,
        base_z: 0.0,
        albedo: 0.6,
        textured: true,
        visible_frames: None,
    }
}

#[test]
fn recalibrates_a_mount_off_by_8_degrees_and_8_cm() -> TestResult {
    for (pitch, height, roll, nominal) in [
        (
            20.0,
            0.45,
            0.0,
            MountJson {
                pitch_deg: 28.0,
                height_m: 0.53,
                roll_deg: 0.0,
            },
        ),
        (
            30.0,
            0.50,
            3.0,
            MountJson {
                pitch_deg: 22.0,
                height_m: 0.42,
                roll_deg: 0.0,
            },
        ),
        (
            15.0,
            0.35,
            -4.0,
            MountJson {
                pitch_deg: 23.0,
                height_m: 0.43,
                roll_deg: 0.0,
            },
        ),
    ] {
        let mut s = scenes::empty_floor();
        s.mount = MountJson {
            pitch_deg: pitch,
            height_m: height,
            roll_deg: roll,
        };
        s.nominal_mount = Some(nominal);
        let report = run(&s, &PipelineConfig::default())?;
        assert_mount(&report, &s.mount);
    }
    Ok(())
}

/// A scene rendered with `mount` through the camera of `base` (same intrinsics).
fn with_mount(base: &Scene, pitch_deg: f64, height_m: f64, roll_deg: f64) -> Scene {
    let mut s = base.clone();
    s.mount = MountJson {
        pitch_deg,
        height_m,
        roll_deg,
    };
    s
}

fn warning_kinds(report: &FrameReport) -> Vec<String> {
    report.warnings.iter().map(|w| w.kind.clone()).collect()
}

#[test]
fn a_jump_from_the_reference_is_rejected_until_strong_frames_agree_on_it() -> TestResult {
    let level = scenes::empty_floor();
    let tilted = with_mount(&level, 32.0, 0.45, 0.0);
    let mut p = Pipeline::new(&level.camera_model()?, &PipelineConfig::default())?;
    let (a, b) = (render(&level)?, render(&tilted)?);
    let first = p.process(&a.left, &a.right)?.report();
    assert_mount(&first, &level.mount);
    assert_eq!(first.calibration.verdict, Some(Verdict::Strong));
    // A 12° jump from the accepted reference: rejected, the reference stays in use.
    for frame in 1..3 {
        let r = p.process(&b.left, &b.right)?.report();
        let c = &r.calibration;
        assert!(!c.accepted, "frame {frame}");
        assert_eq!(c.pitch_deg, first.calibration.pitch_deg, "frame {frame}");
        let reason = c.reason.clone().unwrap_or_default();
        assert!(reason.contains("pitch changed by"), "{reason}");
        let measured = c.measured.ok_or("measurement reported")?;
        assert!((measured.pitch_deg - 32.0).abs() < 0.5, "{measured:?}");
    }
    // The third strong frame in a row that agrees on the new mount replaces the reference.
    let third = p.process(&b.left, &b.right)?.report();
    assert_mount(&third, &tilted.mount);
    assert!(
        warning_kinds(&third).contains(&"calibration_replaced".to_owned()),
        "{:?}",
        third.warnings
    );
    Ok(())
}

/// Issue 13: strong estimates each within the jump limit of the last do not walk the
/// reference away from the nominal mount (the anchor), and with odometry three agreeing
/// frames replace it only when they come from views that differ (a wall filling the view
/// looks the same only from one place; the floor from everywhere).
#[test]
fn small_steps_do_not_walk_the_reference_and_an_override_needs_other_views() -> TestResult {
    use stereonav_pipeline::geometry::Pose2;
    let level = scenes::empty_floor();
    let mut p = Pipeline::new(&level.camera_model()?, &PipelineConfig::default())?;
    let at = |theta_deg: f64| Pose2 {
        x: 0.0,
        y: 0.0,
        theta: f64::to_radians(theta_deg),
    };
    let mut frame =
        |pitch_deg: f64, pose: Pose2| -> Result<FrameReport, Box<dyn std::error::Error>> {
            let r = render(&with_mount(&level, pitch_deg, 0.45, 0.0))?;
            Ok(p.process_at(&r.left, &r.right, None, Some(pose))?.report())
        };
    // 2° off the nominal 20°: a bump, accepted.
    let first = frame(22.0, at(0.0))?;
    assert!(first.calibration.accepted, "{:?}", first.calibration.reason);
    // 2.5° further each (within the 10° jump limit of the last), but beyond 2.5° of the
    // anchor: rejected, the reference stays where it was.
    for pitch in [24.8, 27.0, 27.0] {
        let r = frame(pitch, at(0.0))?;
        let c = &r.calibration;
        assert!(!c.accepted, "{pitch}° accepted");
        let in_use = c.pitch_deg.unwrap_or(f64::NAN);
        assert!((in_use - 22.0).abs() < 0.5, "in use {in_use}°");
        let reason = c.reason.clone().unwrap_or_default();
        assert!(reason.contains("anchored mount"), "{reason}");
    }
    // Three agreeing frames, but from one view: still not replaced. From a view turned 30°,
    // the same floor replaces the reference.
    let turned = frame(27.0, at(30.0))?;
    assert_mount(&turned, &with_mount(&level, 27.0, 0.45, 0.0).mount);
    assert!(
        warning_kinds(&turned).contains(&"calibration_replaced".to_owned()),
        "{:?}",
        turned.warnings
    );
    Ok(())
}

#[test]
fn a_nominal_mount_10_to_15_degrees_off_is_replaced_with_a_warning() -> TestResult {
    for (nominal, seed) in [
        ((30.0, 0.45, 0.0), 1),
        ((5.0, 0.52, 4.0), 2),
        ((35.0, 0.40, -5.0), 3),
    ] {
        let mut s = scenes::empty_floor();
        s.seed = seed;
        s.nominal_mount = Some(MountJson {
            pitch_deg: nominal.0,
            height_m: nominal.1,
            roll_deg: nominal.2,
        });
        let report = run(&s, &PipelineConfig::default())?;
        assert_mount(&report, &s.mount);
        let w = report
            .warnings
            .iter()
            .find(|w| w.kind == "nominal_mount_disagrees")
            .ok_or("nominal_mount_disagrees warning")?;
        // The message names both mounts.
        assert!(
            w.message.contains(&format!("pitch {:.1}°", nominal.0))
                && w.message.contains("pitch 20.0°"),
            "{}",
            w.message
        );
        let path = run_to(&s, [2.0, 0.0])?;
        assert!(
            path.trusted,
            "the replaced mount is this frame's own strong estimate"
        );
    }
    Ok(())
}

#[test]
fn without_nominal_mount_the_first_estimate_is_the_reference() -> TestResult {
    let s = scenes::empty_floor();
    let r = render(&s)?;
    let mut cam = s.camera_model()?;
    cam.mount = None;
    cam.max_disparity = Some(96);
    let mut p = Pipeline::new(&cam, &PipelineConfig::default())?;
    let first = p.process(&r.left, &r.right)?.report();
    assert_mount(&first, &s.mount);
    assert!(p.calibrator().reference().is_some());
    Ok(())
}

#[test]
fn empty_textured_floor_leaves_few_obstacle_pixels_and_no_warning() -> TestResult {
    // Binned 2 × 2 too: the dark background above the horizon once made phantoms there.
    for (seed, binning) in [(1, 1), (2, 1), (3, 1), (1, 2), (2, 2), (3, 2)] {
        let mut s = scenes::empty_floor();
        s.seed = seed;
        let config = PipelineConfig {
            binning,
            ..PipelineConfig::default()
        };
        let report = run(&s, &config)?;
        assert!(
            report.floor_residual_fraction < 0.003,
            "seed {seed}, binning {binning}: {}",
            report.floor_residual_fraction
        );
        assert!(
            report.clusters.is_empty(),
            "seed {seed}, binning {binning}: {:?}",
            report.clusters
        );
        assert!(
            report.warnings.is_empty(),
            "seed {seed}, binning {binning}: {:?}",
            report.warnings
        );
    }
    Ok(())
}

#[test]
fn a_newspaper_is_floor_and_a_5_cm_book_is_not() -> TestResult {
    let mut s = scenes::empty_floor();
    s.flats = vec![FlatSpec {
        center: [1.2, 0.3],
        size: [0.4, 0.3],
        yaw_deg: 0.0,
        thickness: 0.004,
        albedo: 0.85,
    }];
    s.boxes = vec![box_at(1.3, -0.3, [0.25, 0.2, 0.05])];
    let report = run(&s, &PipelineConfig::default())?;
    assert_eq!(report.clusters.len(), 1, "{:?}", report.clusters);
    let book = &report.clusters[0];
    assert_eq!(book.kind, ClusterKind::Positive);
    assert!(
        (book.centroid_m[0] - 1.3).abs() < 0.15 && (book.centroid_m[1] + 0.3).abs() < 0.1,
        "{book:?}"
    );
    Ok(())
}

#[test]
fn clusters_match_the_true_boxes() -> TestResult {
    let mut s = scenes::empty_floor();
    s.boxes = vec![
        box_at(1.5, 0.4, [0.3, 0.3, 0.3]),
        box_at(2.2, -0.5, [0.4, 0.4, 0.5]),
    ];
    let truth = s.obstacles_in_ground_frame();
    // At full resolution and binned 2 × 2 (a binned pixel of disparity is two).
    for binning in [1, 2] {
        let config = PipelineConfig {
            binning,
            ..PipelineConfig::default()
        };
        let report = run(&s, &config)?;
        assert_eq!(
            report.clusters.len(),
            truth.len(),
            "binning {binning}: {:?}",
            report.clusters
        );
        for t in &truth {
            let centre = [(t.min[0] + t.max[0]) / 2.0, (t.min[1] + t.max[1]) / 2.0];
            let k = report
                .clusters
                .iter()
                .find(|k| (k.centroid_m[1] - centre[1]).abs() < 0.15)
                .ok_or("no cluster for a box")?;
            // The visible faces are the front and the top: the nearest point is the front
            // face, within 5 cm plus one pixel of disparity at its depth (Z² / (fx·B)).
            let one_px = t.min[0] * t.min[0] / (450.0 / f64::from(binning) * 0.075);
            assert!(
                (k.min_m[0] - t.min[0]).abs() < 0.05 + one_px,
                "binning {binning}: front {} vs {}",
                k.min_m[0],
                t.min[0]
            );
            assert!(
                (k.max_m[2] - t.max[2]).abs() < 0.05,
                "binning {binning}: top {} vs {}",
                k.max_m[2],
                t.max[2]
            );
            assert!(
                k.min_m[1] > t.min[1] - 0.08 && k.max_m[1] < t.max[1] + 0.08,
                "binning {binning}: {k:?} vs {t:?}"
            );
            // Boxes and pixel counts in full-resolution pixels either way.
            assert!(k.bbox_px[2] < 640 && k.bbox_px[3] < 480, "{k:?}");
        }
    }
    Ok(())
}

#[test]
fn disparity_constraint_separates_overlapping_objects_at_different_depths() -> TestResult {
    // The paper's desk and box: a wide, tall "desk" front at 2.6 m and a box at 1.5 m that
    // overlaps it in the image.
    let mut s = scenes::empty_floor();
    s.boxes = vec![
        box_at(2.6, 0.0, [0.1, 1.4, 0.55]),
        box_at(1.5, 0.1, [0.3, 0.3, 0.35]),
    ];
    let report = run(&s, &PipelineConfig::default())?;
    assert_eq!(report.clusters.len(), 2, "{:?}", report.clusters);
    let (a, b) = (&report.clusters[0], &report.clusters[1]);
    let overlap_u = a.bbox_px[0].max(b.bbox_px[0]) < a.bbox_px[2].min(b.bbox_px[2]);
    let overlap_v = a.bbox_px[1].max(b.bbox_px[1]) < a.bbox_px[3].min(b.bbox_px[3]);
    assert!(
        overlap_u && overlap_v,
        "the test needs overlapping image boxes: {a:?} {b:?}"
    );
    Ok(())
}

#[test]
fn a_stair_going_down_is_a_negative_obstacle_at_its_edge() -> TestResult {
    let mut s = scenes::empty_floor();
    s.drops = vec![DropSpec {
        min: [1.8, -3.0],
        max: [6.0, 3.0],
        depth: 0.17,
    }];
    // Binned 2 × 2 too, where the lower floor's coarser depth splits it into bands of
    // clusters: the nearest one must still start at the edge.
    for binning in [1, 2] {
        let config = PipelineConfig {
            binning,
            ..PipelineConfig::default()
        };
        let report = run(&s, &config)?;
        let k = report
            .clusters
            .iter()
            .filter(|k| k.kind == ClusterKind::Negative)
            .min_by(|a, b| {
                let start = |k: &&stereonav_pipeline::pipeline::ClusterReport| {
                    k.unsafe_min_m.map_or(f64::INFINITY, |u| u[0])
                };
                start(a).total_cmp(&start(b))
            })
            .ok_or(format!("binning {binning}: no drop: {:?}", report.clusters))?;
        let umin = k.unsafe_min_m.ok_or("unsafe area")?;
        // The unsafe floor area starts at the edge (1.8 m), where the upper floor ends.
        assert!(
            (umin[0] - 1.8).abs() < 0.12,
            "binning {binning}: unsafe area starts at {}",
            umin[0]
        );
        assert!(
            k.min_m[2] < -0.1,
            "binning {binning}: points below the floor: {k:?}"
        );
        assert!(
            report
                .clusters
                .iter()
                .all(|k| k.kind == ClusterKind::Negative),
            "binning {binning}: {:?}",
            report.clusters
        );
    }
    Ok(())
}

/// A box near the left edge of the view, where the right camera does not see it: the
/// matcher can only search part of the range there, and the matches that pass its checks
/// lie too far, as a drop or as an obstacle behind the box (seen in the closed loop: such a
/// false obstacle behind the box, out of sight from then on, blocked the goal for good).
/// Every cluster must be the box.
#[test]
fn a_near_box_at_the_left_edge_of_the_view_makes_nothing_behind_it() -> TestResult {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/corridor-box.toml");
    let mut s = Scene::from_toml(&std::fs::read_to_string(path)?, "corridor-box.toml")?;
    // Poses around those where the closed loop saw it: passing the box on its right,
    // turned right, the box's front face at the left edge of the view (two noise seeds).
    let mut wrong = Vec::new();
    for pose_and_binning in [
        (3, 0.696, -0.165, -32.716),
        (3, 0.69, -0.15, -36.1),
        (3, 0.66, -0.14, -32.1),
        (3, 0.73, -0.19, -33.2),
        (3, 0.61, -0.11, -29.8),
        (131, 0.7113, -0.3212, -23.562),
        (131, 0.7662, -0.3453, -23.701),
        (3, 0.5, 0.0, 0.0),
    ]
    .into_iter()
    .flat_map(|pose| [1, 2].map(|binning| (pose, binning)))
    {
        let ((seed, x, y, yaw_deg), binning) = pose_and_binning;
        (s.seed, s.robot.x, s.robot.y, s.robot.yaw_deg) = (seed, x, y, yaw_deg);
        // Binned 2 × 2 too (small phantom clusters in the dark above the walls there once).
        let config = PipelineConfig {
            binning,
            ..PipelineConfig::default()
        };
        let report = run(&s, &config)?;
        let truth = s.obstacles_in_ground_frame();
        let b = truth.first().ok_or("no box")?;
        let near_the_box = |k: &stereonav_pipeline::pipeline::ClusterReport| {
            const SLACK_M: f64 = 0.1;
            k.kind == ClusterKind::Positive
                && (0..2)
                    .all(|a| k.min_m[a] < b.max[a] + SLACK_M && k.max_m[a] > b.min[a] - SLACK_M)
        };
        wrong.extend(
            report
                .clusters
                .iter()
                .filter(|k| !near_the_box(k))
                .map(|k| {
                    (
                        (seed, binning),
                        [x, y, yaw_deg],
                        k.kind,
                        k.centroid_m,
                        k.pixels,
                        k.bbox_px,
                    )
                }),
        );
        // The last pose faces the box: it must be found.
        if yaw_deg == 0.0 {
            assert!(
                report.clusters.iter().any(near_the_box),
                "the box is not seen: {:?}",
                report.clusters
            );
        }
    }
    assert!(wrong.is_empty(), "clusters that are not the box: {wrong:?}");
    Ok(())
}

/// A robot by a stair's edge, turning to face the lower floor: the lower floor fills most of
/// the view and is the lowest large plane, strong frame after frame from views over 25°
/// apart — what an override of the reference asks for. The floor the robot stands on is
/// still in view nearer, so the mount stays, and the lower floor is a drop, not a wrong
/// mount (seen in the closed loop: the 0.45 m mount was replaced by the lower floor's
/// 0.66 m and the floor under the robot became an obstacle around the goal).
#[test]
fn a_lower_floor_beyond_a_stair_edge_never_replaces_the_floor_the_robot_stands_on() -> TestResult {
    use stereonav_pipeline::geometry::Pose2;
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/stair-side.toml");
    let mut s = Scene::from_toml(&std::fs::read_to_string(path)?, "stair-side.toml")?;
    let mut p = Pipeline::new(&s.camera_model()?, &PipelineConfig::default())?;
    let r = render(&s)?;
    let first = p
        .process_at(&r.left, &r.right, None, Some(Pose2::default()))?
        .report();
    assert_mount(&first, &s.mount);
    let mut lower_floor_frames = 0;
    // 0.6 m from the edge (y = 0.1), turning from 69° to 126°: the lower floor in view.
    for k in 0..9 {
        let theta = 1.2 + 0.125 * f64::from(k);
        (s.robot.x, s.robot.y, s.robot.yaw_deg) = (3.44, -0.53, theta.to_degrees());
        let pose = Pose2 {
            x: 3.44,
            y: -0.53,
            theta,
        };
        let r = render(&s)?;
        let report = p.process_at(&r.left, &r.right, None, Some(pose))?.report();
        let c = &report.calibration;
        let height = c.height_m.unwrap_or(f64::NAN);
        assert!(
            (height - s.mount.height_m).abs() < 0.03,
            "heading {theta:.2}: mount in use {height:.3} m, {:?}",
            c.reason
        );
        let kinds = warning_kinds(&report);
        for kind in ["calibration_replaced", "implausible_geometry"] {
            assert!(
                !kinds.contains(&kind.to_owned()),
                "heading {theta:.2}: {kind}: {:?}",
                report.warnings
            );
        }
        let measured = c.measured.map_or(0.0, |m| m.height_m);
        if measured > s.mount.height_m + 0.1 {
            let reason = c.reason.clone().unwrap_or_default();
            assert!(reason.contains("below the floor in use"), "{reason}");
            lower_floor_frames += 1;
        }
    }
    // The case this test is about happened: most frames found the lower floor.
    assert!(lower_floor_frames >= 5, "{lower_floor_frames} frames");
    Ok(())
}

/// A robot at a stair's edge, facing it: its nearest floor ray reaches beyond the edge, so
/// it sees the lower floor only, strong, from views over 25° apart as it turns. That plane,
/// parallel to the accepted floor and 0.17 m below it, never replaces the floor (taken as
/// the floor, the stair would be cleared from the memory and planned over); the frames say
/// that their world is not to be believed.
#[test]
fn a_lower_floor_filling_the_view_at_a_stair_edge_never_replaces_the_accepted_floor() -> TestResult
{
    use stereonav_pipeline::geometry::Pose2;
    let mut s = scenes::empty_floor();
    s.drops = vec![DropSpec {
        min: [0.35, -3.0],
        max: [6.0, 3.0],
        depth: 0.17,
    }];
    let mut p = Pipeline::new(&s.camera_model()?, &PipelineConfig::default())?;
    let mut frame = |x: f64, yaw_deg: f64| -> Result<FrameReport, Box<dyn std::error::Error>> {
        (s.robot.x, s.robot.y, s.robot.yaw_deg) = (x, 0.0, yaw_deg);
        let r = render(&s)?;
        let pose = Pose2 {
            x,
            y: 0.0,
            theta: yaw_deg.to_radians(),
        };
        Ok(p.process_at(&r.left, &r.right, None, Some(pose))?.report())
    };
    // 3.35 m from the edge: the floor it stands on fills most of the view.
    let first = frame(-3.0, 0.0)?;
    assert_mount(&first, &scenes::empty_floor().mount);
    let mut below = 0;
    for yaw_deg in [-20.0, -10.0, 0.0, 10.0, 20.0, 30.0] {
        let report = frame(0.0, yaw_deg)?;
        let c = &report.calibration;
        let height = c.height_m.unwrap_or(f64::NAN);
        assert!(
            (height - 0.45).abs() < 0.03,
            "{yaw_deg}°: mount in use {height:.3} m, {:?}",
            c.reason
        );
        let kinds = warning_kinds(&report);
        assert!(
            !kinds.contains(&"calibration_replaced".to_owned()),
            "{yaw_deg}°: {:?}",
            report.warnings
        );
        if c.reason
            .as_deref()
            .is_some_and(|r| r.contains("below the accepted floor"))
        {
            below += 1;
            assert!(
                kinds.contains(&"implausible_geometry".to_owned()),
                "{yaw_deg}°: {kinds:?}"
            );
        }
    }
    // The case this test is about happened: the lower floor was found, strong, 3+ times.
    assert!(below >= 3, "{below} frames");
    Ok(())
}

#[test]
fn a_hole_is_a_negative_obstacle() -> TestResult {
    let mut s = scenes::empty_floor();
    s.drops = vec![DropSpec {
        min: [1.2, -0.3],
        max: [1.7, 0.3],
        depth: 0.2,
    }];
    let report = run(&s, &PipelineConfig::default())?;
    let k = report
        .clusters
        .iter()
        .find(|k| k.kind == ClusterKind::Negative)
        .ok_or("no negative cluster")?;
    let (umin, umax) = (
        k.unsafe_min_m.ok_or("unsafe")?,
        k.unsafe_max_m.ok_or("unsafe")?,
    );
    assert!(
        umin[0] > 1.1 && umax[0] < 1.8 && umin[1] > -0.4 && umax[1] < 0.4,
        "{umin:?} {umax:?}"
    );
    Ok(())
}

#[test]
fn a_textureless_floor_patch_raises_a_texture_gap_warning() -> TestResult {
    let mut s = scenes::empty_floor();
    s.textureless = vec![PatchSpec {
        min: [1.0, -0.5],
        max: [1.8, 0.5],
        albedo: 0.9,
    }];
    let r = render(&s)?;
    let report = run(&s, &PipelineConfig::default())?;
    let gap = report
        .warnings
        .iter()
        .find(|w| w.kind == "texture_gap")
        .ok_or("no warning")?;
    let [u0, v0, u1, v1] = gap.bbox_px.ok_or("bbox")?;
    // The patch's image box, from the ground truth render, overlaps the warning's box.
    let cam = s.camera_model()?;
    let frame = stereonav_pipeline::geometry::GroundFrame::new(&cam, &s.mount());
    let centre = frame.ground_to_camera([1.4, 0.0, 0.0]);
    let (uc, vc) = (
        cam.fx * centre[0] / centre[2] + cam.cx,
        cam.fy * centre[1] / centre[2] + cam.cy,
    );
    assert!(
        (f64::from(u0)..=f64::from(u1)).contains(&uc)
            && (f64::from(v0)..=f64::from(v1)).contains(&vc),
        "{gap:?} vs ({uc}, {vc})"
    );
    assert!(r.left.width() == 640);
    Ok(())
}

#[test]
fn learned_floor_profile_suppresses_the_floor() -> TestResult {
    let s = scenes::empty_floor();
    let r = render(&s)?;
    let config = PipelineConfig {
        ground: stereonav_pipeline::ground::GroundConfig {
            model: FloorModelKind::Learned,
            ..Default::default()
        },
        ..Default::default()
    };
    let mut p = Pipeline::new(&s.camera_model()?, &config)?;
    for _ in 0..3 {
        p.process(&r.left, &r.right)?;
    }
    let report = p.process(&r.left, &r.right)?.report();
    assert!(
        report.floor_residual_fraction < 0.003,
        "{}",
        report.floor_residual_fraction
    );
    // With a box, the learned floor still lets the box through.
    let mut with_box = s.clone();
    with_box.boxes = vec![box_at(1.5, 0.0, [0.3, 0.3, 0.3])];
    let rb = render(&with_box)?;
    let report = p.process(&rb.left, &rb.right)?.report();
    assert_eq!(report.clusters.len(), 1, "{:?}", report.clusters);
    Ok(())
}

#[test]
fn too_few_floor_points_is_reported_not_an_error() -> TestResult {
    // A wall right in front of the camera hides the floor.
    let mut s = scenes::empty_floor();
    s.boxes = vec![box_at(0.35, 0.0, [0.1, 4.0, 2.0])];
    let report = run(&s, &PipelineConfig::default())?;
    assert!(!report.calibration.accepted);
    let reason = report.calibration.reason.clone().unwrap_or_default();
    assert!(
        reason.contains("weak estimate") || reason.contains("no floor plane"),
        "{reason}"
    );
    // The nominal mount stays in use, unconfirmed: the frame says so and is not trusted.
    assert_eq!(report.calibration.pitch_deg, Some(s.mount.pitch_deg));
    assert!(!report.calibration.confirmed);
    assert!(warning_kinds(&report).contains(&"weak_calibration".to_owned()));
    assert!(!run_to(&s, [1.0, 0.0])?.trusted);
    Ok(())
}

#[test]
fn map_marks_obstacles_floor_and_unseen_cells() -> TestResult {
    use stereonav_pipeline::map::{FREE, OCCUPIED, UNKNOWN};
    let mut s = scenes::empty_floor();
    s.boxes = vec![box_at(1.5, 0.0, [0.3, 0.3, 0.4])];
    s.drops = vec![DropSpec {
        min: [2.5, 0.6],
        max: [3.5, 1.4],
        depth: 0.2,
    }];
    let r = render(&s)?;
    let mut p = Pipeline::new(&s.camera_model()?, &PipelineConfig::default())?;
    let frame = p.process_to(&r.left, &r.right, Some([2.5, -0.6]))?;
    let map = frame.map.ok_or("map")?;
    let at = |x: f64, y: f64| map.cell_of(x, y).map(|(c, r)| map.get(c, r));
    // The box's front face and the floor before it.
    assert_eq!(at(1.36, 0.0), Some(OCCUPIED));
    assert_eq!(at(1.0, 0.0), Some(FREE));
    // Right behind the box: hidden by it.
    assert_eq!(at(2.2, 0.0), Some(UNKNOWN));
    // Outside the field of view (hard left, close by) and at the robot's feet.
    assert_eq!(at(0.6, 2.0), Some(UNKNOWN));
    assert_eq!(at(0.1, 0.0), Some(UNKNOWN));
    // The hole: its unsafe floor area is occupied.
    assert_eq!(at(2.6, 1.0), Some(OCCUPIED));
    let path = frame.path.ok_or("path")?;
    assert_eq!(path.status, stereonav_pipeline::plan::PlanStatus::Found);
    Ok(())
}

/// A living room seen from a camera `height_m` up, pitched 35° down: a low bed, a sofa, a
/// table on legs and boxes fill the lower half of the image; floor shows between them and
/// beyond.
fn cluttered_room(height_m: f64, seed: u64) -> Scene {
    let mut s = scenes::empty_floor();
    s.seed = seed;
    s.mount = MountJson {
        pitch_deg: 35.0,
        height_m,
        roll_deg: 2.0,
    };
    let d = 0.6 * height_m; // the nearest furniture keeps to the bottom of the view
    let mut table = vec![BoxSpec {
        base_z: 0.72,
        ..box_at(d + 1.1, 0.55, [0.8, 0.9, 0.04])
    }];
    for (dx, dy) in [(-0.35, -0.4), (-0.35, 0.4), (0.35, -0.4), (0.35, 0.4)] {
        table.push(box_at(d + 1.1 + dx, 0.55 + dy, [0.05, 0.05, 0.72]));
    }
    s.boxes = [
        vec![
            // A low bed across the right of the view, a sofa behind it.
            box_at(d + 0.7, -0.55, [1.0, 1.2, 0.45]),
            box_at(d + 2.0, -0.8, [0.8, 1.6, 0.8]),
            box_at(d + 0.3, 0.35, [0.3, 0.3, 0.3]),
            box_at(d + 0.5, 1.0, [0.4, 0.3, 0.5]),
        ],
        table,
    ]
    .concat();
    s.walls = vec![WallSpec {
        from: [d + 3.2, -3.0],
        to: [d + 3.2, 3.0],
        height: 2.4,
        thickness: 0.1,
        albedo: 0.7,
        textured: true,
    }];
    s
}

#[test]
fn a_high_camera_over_a_cluttered_room_finds_the_floor_not_the_furniture() -> TestResult {
    for (height, seed) in [(1.8, 3), (1.5, 2), (1.2, 1)] {
        let s = cluttered_room(height, seed);
        let report = run(&s, &PipelineConfig::default())?;
        assert_eq!(
            report.calibration.verdict,
            Some(Verdict::Strong),
            "h {height}: {:?}",
            report.calibration
        );
        // 1.2–1.8 m up the floor is 1.5–4 m away (9–25 px of disparity), and the bottom
        // 10 cm of every face standing on it lies within the fit's 0.75 px: a looser bound
        // than the 0.45 m camera's 0.5° / 1 cm.
        let c = &report.calibration;
        let (p, h) = (
            c.pitch_deg.unwrap_or(f64::NAN),
            c.height_m.unwrap_or(f64::NAN),
        );
        assert!(c.accepted && c.confirmed, "h {height}: {c:?}");
        assert!(
            (p - s.mount.pitch_deg).abs() < 1.0 && (h - height).abs() < 0.03,
            "h {height}: pitch {p}, height {h}"
        );
        // The bed stands out as an obstacle; the floor before it is not one.
        let bed = [0.6 * height + 0.7, -0.55];
        assert!(
            report
                .clusters
                .iter()
                .any(|k| k.kind == ClusterKind::Positive
                    && (k.min_m[0]..=k.max_m[0]).contains(&bed[0])
                    && (k.min_m[1]..=k.max_m[1]).contains(&bed[1])),
            "h {height}: no cluster over the bed in {:?}",
            report.clusters
        );
        assert!(
            report
                .clusters
                .iter()
                .all(|k| k.nearest_m > 0.6 * height + 0.1),
            "h {height}: an obstacle before the furniture: {:?}",
            report.clusters
        );
    }
    Ok(())
}

#[test]
fn a_cluttered_room_with_a_nominal_mount_12_degrees_off_is_recalibrated() -> TestResult {
    let mut s = cluttered_room(1.5, 4);
    s.nominal_mount = Some(MountJson {
        pitch_deg: 23.0,
        height_m: 1.4,
        roll_deg: 0.0,
    });
    let config = PipelineConfig::default();
    let r = render(&s)?;
    let mut p = Pipeline::new(&s.camera_model()?, &config)?;
    // Overwhelming floor at once, else the third frame in a row: either way with the
    // warning.
    let mut warned = false;
    let mut last = None;
    for _ in 0..config.ground.override_frames {
        let report = p.process(&r.left, &r.right)?.report();
        warned |= warning_kinds(&report).contains(&"nominal_mount_disagrees".to_owned());
        last = Some(report);
    }
    assert!(warned);
    assert_mount(&last.ok_or("a frame")?, &s.mount);
    Ok(())
}

#[test]
fn low_and_steep_cameras_are_calibrated_too() -> TestResult {
    // The ends of the range a robot camera is mounted in: 0.2 m up looking 10° down,
    // 0.3 m up looking 45° down, each with a box in view.
    for (pitch, height, roll) in [(10.0, 0.2, 0.0), (45.0, 0.3, -3.0)] {
        let mut s = with_mount(&scenes::empty_floor(), pitch, height, roll);
        s.boxes = vec![box_at(1.2, 0.3, [0.3, 0.3, 0.3])];
        let mut cam = s.camera_model()?;
        cam.mount = None;
        cam.max_disparity = Some(128);
        let r = render(&s)?;
        let mut p = Pipeline::new(&cam, &PipelineConfig::default())?;
        let report = p.process(&r.left, &r.right)?.report();
        assert_eq!(
            report.calibration.verdict,
            Some(Verdict::Strong),
            "{pitch}°"
        );
        assert_mount(&report, &s.mount);
    }
    Ok(())
}

#[test]
fn a_drop_over_the_whole_floor_under_a_wrong_mount_is_implausible_geometry() -> TestResult {
    // A nominal mount 10° too steep predicts the floor nearer than it is: the floor then
    // reads as below it everywhere. Told not to give way at once, the pipeline keeps the
    // nominal for this frame and says that its world is not to be believed.
    let mut s = scenes::empty_floor();
    s.nominal_mount = Some(MountJson {
        pitch_deg: 30.0,
        height_m: 0.45,
        roll_deg: 0.0,
    });
    let mut config = PipelineConfig::default();
    config.ground.single_frame_override = 100.0;
    let r = render(&s)?;
    let mut p = Pipeline::new(&s.camera_model()?, &config)?;
    let frame = p.process_to(&r.left, &r.right, Some([2.0, 0.0]))?;
    let report = frame.report();
    assert!(!report.calibration.accepted);
    let kinds = warning_kinds(&report);
    for kind in ["implausible_geometry", "nominal_mount_disagrees"] {
        assert!(
            kinds.contains(&kind.to_owned()),
            "{kind} missing: {kinds:?}"
        );
    }
    assert!(!report.path.ok_or("path")?.trusted);
    Ok(())
}

/// What one frame of the room answers, run on a pool of `threads` threads: the disparity,
/// the pixel labels, the clusters, the map and the path (timings left out).
type Answer = (
    Vec<f32>,
    Vec<u16>,
    Vec<stereonav_pipeline::segment::Cluster>,
    Option<stereonav_pipeline::map::OccupancyGrid>,
    Option<Vec<[f64; 2]>>,
);

fn room_answer(threads: usize) -> Result<Answer, Box<dyn std::error::Error>> {
    let scene = scenes::room();
    let r = render(&scene)?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()?;
    let camera = scene.camera_model()?;
    pool.install(|| -> Result<Answer, stereonav_pipeline::PipelineError> {
        let mut p = Pipeline::new(&camera, &PipelineConfig::default())?;
        let f = p.process_to(&r.left, &r.right, Some([3.0, 0.0]))?;
        Ok((
            f.disparity.values().to_vec(),
            f.labels.to_vec(),
            f.clusters.to_vec(),
            f.map.cloned(),
            f.path.map(|p| p.waypoints_m),
        ))
    })
    .map_err(Into::into)
}

/// Stages split into bands across threads (stereo strips, floor rows, map rows merged by
/// the larger cell value) give the same answer on one thread and on several, the map and
/// the path included.
#[test]
fn the_answer_does_not_depend_on_the_number_of_threads() -> TestResult {
    let one = room_answer(1)?;
    assert!(one.1.iter().any(|&l| l >= 3), "the room has clusters");
    let map = one.3.as_ref().ok_or("a map")?;
    assert!(map.data.contains(&100) && map.data.contains(&0));
    assert!(one.4.as_ref().is_some_and(|w| w.len() > 1), "a path");
    for threads in [2, 3] {
        let many = room_answer(threads)?;
        assert!(one.0 == many.0, "disparity differs with {threads} threads");
        assert!(one.1 == many.1, "labels differ with {threads} threads");
        assert_eq!(one.2, many.2, "clusters with {threads} threads");
        assert!(one.3 == many.3, "map differs with {threads} threads");
        assert_eq!(one.4, many.4, "path with {threads} threads");
    }
    Ok(())
}
