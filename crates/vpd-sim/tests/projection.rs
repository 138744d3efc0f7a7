//! Ground-truth lane-mask pixels, back-projected to the road with the calibration and /tf the
//! log carries, lie on the true marking lines (within 5 cm of the painted strip).

use std::sync::Arc;
use vpd_sim::{CameraMsgs, Frame, Track, World, WorldConfig};

/// Rotates v by the quaternion (x, y, z, w).
fn qrot(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
    let [x, y, z, w] = q;
    let m = [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ];
    std::array::from_fn(|i| m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2])
}

#[test]
fn lane_mask_back_projects_onto_the_marking_lines() {
    for (track, s, offset, heading, size) in [
        ("track-a", 10.0, 0.0, 0.0, (228, 228)),
        ("track-a", 10.0, 0.4, -0.02, (320, 180)),
        ("track-a", 1240.0, 0.8, 0.03, (228, 228)), // the 30 m bend
        ("track-a", 300.0, -1.2, -0.05, (228, 228)),
        ("track-b", 1230.0, 0.3, 0.02, (228, 228)), // a 50 m bend
        ("track-b", 2650.0, 0.0, 0.0, (228, 228)),
    ] {
        let t = Arc::new(Track::builtin(track).unwrap());
        let cfg = WorldConfig {
            start_s: s,
            start_offset: offset,
            start_heading: heading,
            ..Default::default()
        };
        let mut world = World::new(t.clone(), &cfg);
        world.set_camera(vpd_sim::Camera::with_size(size.0, size.1));
        let mut frame = Frame::new(world.camera.intrinsics.width, world.camera.intrinsics.height);
        world.render(&mut frame);
        // The calibration and transform as the log carries them.
        let cal = world.camera.calibration(0);
        let tf = &world.camera.transform(0).transforms[0];
        let q = tf.rotation.unwrap();
        let q = [q.x, q.y, q.z, q.w];
        let tr = tf.translation.unwrap();
        let (fx, cx, fy, cy) = (cal.k[0], cal.k[2], cal.k[4], cal.k[5]);
        let ego = world.ego_pose();
        let (sp, cp) = ego.heading.sin_cos();
        let lay = t.layout;
        let centre = lay.lane_centre(world.lane_index);
        let lines = [centre + 0.5 * lay.lane_width, centre - 0.5 * lay.lane_width];
        let (mut n_left, mut n_right, mut worst) = (0, 0, 0.0f64);
        let (mut s_hint, w) = (world.s(), cal.width as usize);
        for (i, &m) in frame.mask.iter().enumerate() {
            if m == 0 {
                continue;
            }
            let (u, v) = ((i % w) as f64, (i / w) as f64);
            let ray = qrot(q, [(u - cx) / fx, (v - cy) / fy, 1.0]);
            assert!(
                ray[2] < 0.0,
                "{track} s {s}: mask pixel ({u}, {v}) above the horizon"
            );
            let k = -tr.z / ray[2];
            let (bx, by) = (tr.x + k * ray[0], tr.y + k * ray[1]);
            let (wx, wy) = (ego.x + bx * cp - by * sp, ego.y + bx * sp + by * cp);
            let (s2, n) = t.project_near(wx, wy, s_hint);
            s_hint = s2;
            let d =
                lines.iter().map(|l| (n - l).abs()).fold(f64::INFINITY, f64::min) - 0.5 * lay.marking_width;
            worst = worst.max(d);
            assert!(
                d <= 0.05,
                "{track} s {s}: pixel ({u}, {v}) is {d:.3} m off the marking (n {n:.3})"
            );
            if (n - lines[0]).abs() < (n - lines[1]).abs() {
                n_left += 1;
            } else {
                n_right += 1;
            }
        }
        assert!(
            n_left > 150 && n_right > 150,
            "{track} s {s}: both lines labelled: {n_left} {n_right}"
        );
        eprintln!("{track} s {s}: {n_left} + {n_right} mask pixels, worst {worst:.4} m beyond the paint");
    }
}

#[test]
fn rendering_is_deterministic_and_seeded() {
    let t = Arc::new(Track::builtin("track-a").unwrap());
    let a = World::new(
        t.clone(),
        &WorldConfig {
            style_seed: 3,
            start_s: 500.0,
            lead: Some((
                20.0,
                vpd_sim::SpeedProfile {
                    base: 15.0,
                    amplitude: 0.0,
                    period: 0.0,
                },
            )),
            ..Default::default()
        },
    );
    let mut f1 = Frame::new(228, 228);
    let mut f2 = Frame::new(228, 228);
    a.render(&mut f1);
    a.clone().render(&mut f2);
    assert_eq!(f1.rgb, f2.rgb);
    assert!(f1.lead_box.is_some(), "the lead car 20 m ahead is in view");
    let b = World::new(
        t,
        &WorldConfig {
            style_seed: 4,
            start_s: 500.0,
            ..Default::default()
        },
    );
    b.render(&mut f2);
    assert_ne!(f1.rgb, f2.rgb, "another seed, another look");
}

/// The ground-truth box frames the lead car: it contains the projection of the car's rear and
/// its height matches the car's at that distance.
#[test]
fn lead_box_frames_the_lead_car() {
    let t = Arc::new(Track::builtin("track-b").unwrap());
    for gap in [12.0, 25.0, 50.0] {
        let lead = Some((
            gap,
            vpd_sim::SpeedProfile {
                base: 15.0,
                amplitude: 0.0,
                period: 0.0,
            },
        ));
        let w = World::new(
            t.clone(),
            &WorldConfig {
                start_s: 1640.0,
                lead,
                ..Default::default()
            },
        );
        let mut f = Frame::new(228, 228);
        w.render(&mut f);
        let [x, y, bw, bh] = f.lead_box.expect("lead in view");
        let cam = w.camera;
        // Rear face centre at mid height, gap - half a car ahead of base_link.
        let d = gap - 0.5 * 4.5;
        let (u, v, _) = cam.project(d, 0.0, 0.7);
        assert!(
            u + 0.5 > x && u + 0.5 < x + bw && v + 0.5 > y && v + 0.5 < y + bh,
            "gap {gap}: ({u}, {v}) outside {:?}",
            f.lead_box
        );
        let expect_h = cam.intrinsics.fy * 1.42 / d;
        assert!(
            bh > 0.9 * expect_h && bh < 1.4 * expect_h,
            "gap {gap}: height {bh} vs {expect_h}"
        );
        let expect_w = cam.intrinsics.fx * 1.8 / d;
        assert!(
            bw > 0.95 * expect_w && bw < 1.3 * expect_w,
            "gap {gap}: width {bw} vs {expect_w}"
        );
        // The car is drawn where the box is: its pixels differ from the empty road's.
        let empty = World::new(
            t.clone(),
            &WorldConfig {
                start_s: 1640.0,
                ..Default::default()
            },
        );
        let mut g = Frame::new(228, 228);
        empty.render(&mut g);
        let (cu, cv) = ((x + 0.5 * bw) as usize, (y + 0.5 * bh) as usize);
        let i = 3 * (cv * 228 + cu);
        assert_ne!(f.rgb[i..i + 3], g.rgb[i..i + 3]);
    }
}
