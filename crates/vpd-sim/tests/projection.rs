//! Ground-truth lane-mask pixels, back-projected to the road with the calibration and /tf the
//! log carries, lie on the true marking lines (within 5 cm of the painted strip).

use std::sync::Arc;
use vpd_sim::{Frame, Track, World, WorldConfig};

/// Rotates v by the quaternion (x, y, z, w).
fn qrot(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
    let [x, y, z, w] = q;
    let m = [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
        [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
        [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
    ];
    std::array::from_fn(|i| m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2])
}

#[test]
fn lane_mask_back_projects_onto_the_marking_lines() {
    for (track, s, offset, heading) in [
        ("track-a", 10.0, 0.0, 0.0),
        ("track-a", 1240.0, 0.8, 0.03),  // the 30 m bend
        ("track-a", 300.0, -1.2, -0.05),
        ("track-b", 1000.0, 0.3, 0.02),  // the 20 m hairpin ahead
        ("track-b", 700.0, 0.0, 0.0),
    ] {
        let t = Arc::new(Track::builtin(track).unwrap());
        let cfg = WorldConfig { start_s: s, start_offset: offset, start_heading: heading, ..Default::default() };
        let world = World::new(t.clone(), &cfg);
        let mut frame = Frame::new(world.camera.width, world.camera.height);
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
            assert!(ray[2] < 0.0, "{track} s {s}: mask pixel ({u}, {v}) above the horizon");
            let k = -tr.z / ray[2];
            let (bx, by) = (tr.x + k * ray[0], tr.y + k * ray[1]);
            let (wx, wy) = (ego.x + bx * cp - by * sp, ego.y + bx * sp + by * cp);
            let (s2, n) = t.project_near(wx, wy, s_hint);
            s_hint = s2;
            let d = lines.iter().map(|l| (n - l).abs()).fold(f64::INFINITY, f64::min) - 0.5 * lay.marking_width;
            worst = worst.max(d);
            assert!(d <= 0.05, "{track} s {s}: pixel ({u}, {v}) is {d:.3} m off the marking (n {n:.3})");
            if (n - lines[0]).abs() < (n - lines[1]).abs() {
                n_left += 1;
            } else {
                n_right += 1;
            }
        }
        assert!(n_left > 150 && n_right > 150, "{track} s {s}: both lines labelled: {n_left} {n_right}");
        eprintln!("{track} s {s}: {n_left} + {n_right} mask pixels, worst {worst:.4} m beyond the paint");
    }
}

#[test]
fn rendering_is_deterministic_and_seeded() {
    let t = Arc::new(Track::builtin("track-a").unwrap());
    let a = World::new(t.clone(), &WorldConfig { style_seed: 3, start_s: 500.0, lead: Some((20.0, vpd_sim::SpeedProfile { base: 15.0, amplitude: 0.0, period: 0.0 })), ..Default::default() });
    let mut f1 = Frame::new(228, 228);
    let mut f2 = Frame::new(228, 228);
    a.render(&mut f1);
    a.clone().render(&mut f2);
    assert_eq!(f1.rgb, f2.rgb);
    assert!(f1.lead_box.is_some(), "the lead car 20 m ahead is in view");
    let b = World::new(t, &WorldConfig { style_seed: 4, start_s: 500.0, ..Default::default() });
    b.render(&mut f2);
    assert_ne!(f1.rgb, f2.rgb, "another seed, another look");
}
