//! The flap as the endoscope sees it: the cut shows while the flap lies flat (its pixels
//! clearly darker than the pad's), at the camera's size and at the training size; frames
//! are byte-identical for the same state; a lifted flap uncovers the target and darkens
//! what it hides from the light around it.

use sim::render::{default_eye, Renderer};
use sim::world::{geom, EpisodeSpec, JudgeConfig, RenderState, World, WorldConfig};

/// The state at the start of the default episode (flap flat), the instruments moved behind
/// the lens so that they cover none of the points looked at.
fn start_state() -> RenderState {
    let w = World::new(
        &WorldConfig::default(),
        &EpisodeSpec::default(),
        &JudgeConfig::default(),
    );
    let mut rs = w.render_state();
    assert_eq!(rs.flap_angle, 0.0);
    for arm in &mut rs.arms {
        arm.0 = [0.0, -1.0, 0.2];
        arm.1 = [0.0, -1.0, 0.2];
    }
    rs
}

fn luma(r: &Renderer, px: (usize, usize)) -> f64 {
    let (w, _) = r.size();
    let i = 3 * (px.1 * w + px.0);
    let p = &r.rgb[i..i + 3];
    0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64
}

fn rgb(r: &Renderer, px: (usize, usize)) -> [u8; 3] {
    let (w, _) = r.size();
    let i = 3 * (px.1 * w + px.0);
    [r.rgb[i], r.rgb[i + 1], r.rgb[i + 2]]
}

/// Pixel of the board point (x, y, z).
fn px(r: &Renderer, rs: &RenderState, x: f64, y: f64, z: f64) -> (usize, usize) {
    r.pixel_of(rs.pose.to_world([x, y, z]))
        .expect("point in view")
}

/// Along both free edges of the flap: (on the cut, on the pad outside it, on the flap
/// inside it), `off` metres either side of the cut, at pad height.
fn cut_samples(rs: &RenderState, off: f64) -> Vec<([f64; 2], [f64; 2], [f64; 2])> {
    let hy = geom::HINGE_Y;
    let hb = rs.flap_base / 2.0;
    let tip = [0.0, hy - rs.flap_length];
    let mut out = Vec::new();
    for s in [-1.0f64, 1.0] {
        let a = [s * hb, hy];
        let (dx, dy) = (tip[0] - a[0], tip[1] - a[1]);
        let l = (dx * dx + dy * dy).sqrt();
        // Unit normal pointing away from the flap (the flap lies towards x = 0).
        let mut n = [dy / l, -dx / l];
        if n[0] * s < 0.0 {
            n = [-n[0], -n[1]];
        }
        for k in 0..12 {
            let t = 0.15 + 0.7 * k as f64 / 11.0;
            let c = [a[0] + t * dx, a[1] + t * dy];
            out.push((
                c,
                [c[0] + off * n[0], c[1] + off * n[1]],
                [c[0] - off * n[0], c[1] - off * n[1]],
            ));
        }
    }
    out
}

/// (min, median) of the cut's contrast against the pad beside it, and the median of the
/// pad's and the flap's luma, for a renderer of `w`×`h`.
fn cut_contrast(w: u32, h: u32, off: f64) -> (f64, f64, f64, f64) {
    let rs = start_state();
    let mut r = Renderer::new(w, h, 40.0, default_eye());
    r.render(&rs);
    let z = geom::PAD_TOP;
    let mut contrast = Vec::new();
    let (mut pads, mut flaps) = (Vec::new(), Vec::new());
    for (c, p, f) in cut_samples(&rs, off) {
        let lc = luma(&r, px(&r, &rs, c[0], c[1], z));
        let lp = luma(&r, px(&r, &rs, p[0], p[1], z));
        let lf = luma(&r, px(&r, &rs, f[0], f[1], z));
        contrast.push((lp - lc) / lp);
        pads.push(lp);
        flaps.push(lf);
    }
    let med = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let min = contrast.iter().cloned().fold(f64::MAX, f64::min);
    (min, med(&mut contrast), med(&mut pads), med(&mut flaps))
}

#[test]
fn flat_flap_shows_its_cut_at_the_camera_size() {
    let (min, median, pad, flap) = cut_contrast(640, 480, 0.0025);
    eprintln!(
        "640x480: cut contrast min {min:.2} median {median:.2}, pad {pad:.0}, flap {flap:.0}"
    );
    assert!(
        min > 0.35,
        "every cut pixel clearly darker than the pad ({min:.2})"
    );
    assert!(median > 0.6, "the cut is a dark line ({median:.2})");
    // Pad and flap are one material: the outline, not the colour, tells them apart.
    assert!(
        (pad - flap).abs() / pad < 0.1,
        "pad {pad:.0} vs flap {flap:.0}"
    );
}

#[test]
fn flat_flap_shows_its_cut_at_the_training_size() {
    // 128×96: the groove is under a pixel wide, so it darkens its pixels only in part.
    let (min, median, pad, _) = cut_contrast(128, 96, 0.004);
    eprintln!("128x96: cut contrast min {min:.2} median {median:.2}, pad {pad:.0}");
    assert!(min > 0.2, "the cut never vanishes ({min:.2})");
    assert!(
        median > 0.2,
        "the cut shows at the training size ({median:.2})"
    );
}

#[test]
fn same_state_same_bytes() {
    let mut rs = start_state();
    let mut a = Renderer::new(640, 480, 40.0, default_eye());
    let mut b = Renderer::new(640, 480, 40.0, default_eye());
    for deg in [0.0f64, 60.0, 0.0] {
        rs.flap_angle = deg.to_radians();
        a.render(&rs);
        let first = a.rgb.clone();
        // Again from the cached background, and from a fresh renderer.
        a.render(&rs);
        b.render(&rs);
        assert!(a.rgb == first, "{deg}°: re-render differs");
        assert!(b.rgb == first, "{deg}°: another renderer differs");
    }
}

#[test]
fn lifted_flap_uncovers_and_darkens() {
    let mut rs = start_state();
    let mut r = Renderer::new(640, 480, 40.0, default_eye());
    r.render(&rs);
    let flat = r.rgb.clone();
    rs.flap_angle = 60f64.to_radians();
    r.render(&rs);
    let hy = geom::HINGE_Y;
    let hb = rs.flap_base / 2.0;
    let l = rs.flap_length;
    let at = |img: &[u8], p: (usize, usize)| {
        let i = 3 * (p.1 * 640 + p.0);
        [img[i], img[i + 1], img[i + 2]]
    };
    // Under the flap: the target patch now, red where the flap's top was.
    for s in [0.4, 0.55, 0.7] {
        let p = px(&r, &rs, 0.0, hy - s * l, geom::BOARD_TOP);
        let (before, now) = (at(&flat, p), rgb(&r, p));
        eprintln!("under the flap at {s}: flat {before:?}, lifted {now:?}");
        assert!(now != before);
        assert!(now[0] as f64 > 2.5 * now[1] as f64, "target shows: {now:?}");
    }
    // The exposed floor is darker near the hinge, where the flap hides more of the sky.
    let near = luma(&r, px(&r, &rs, 0.0, hy - 0.3 * l, geom::BOARD_TOP));
    let far = luma(&r, px(&r, &rs, 0.0, hy - 0.6 * l, geom::BOARD_TOP));
    eprintln!("target near hinge {near:.0}, farther {far:.0}");
    assert!(near < 0.9 * far, "near {near:.0} far {far:.0}");
    // The pad beside the hinge ends: darkened by the raised flap.
    for s in [-1.0, 1.0] {
        let p = px(&r, &rs, s * (hb + 0.003), hy - 0.003, geom::PAD_TOP);
        let (before, now) = (luma_of(at(&flat, p)), luma(&r, p));
        eprintln!("pad beside hinge ({s}): flat {before:.0}, lifted {now:.0}");
        assert!(now < 0.95 * before, "flat {before:.0} lifted {now:.0}");
    }
}

fn luma_of(p: [u8; 3]) -> f64 {
    0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64
}
