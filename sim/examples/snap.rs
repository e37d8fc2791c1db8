//! Writes rendered frames as PNG (uncompressed) for eyeballing the renderer, one per phase
//! of a seeded expert retraction (flat, approach, grasp, lift to 30° and 70°, hold), at
//! the camera's default 640×480 and at the training size 128×96 (also 4× enlarged, to
//! look at), and prints the renderer's frame times:
//! `cargo run -p sim --example snap -- /tmp/snap [seed]`.
use std::time::Instant;

use sim::config::AtiConfig;
use sim::expert::{run_expert, ExpertConfig, LocalRig, RigIo, Scene};
use sim::render::{default_eye, Renderer};
use sim::world::{EpisodeSpec, JudgeConfig, RenderState, World, WorldConfig};
use sim::SimError;

fn crc32(data: &[u8]) -> u32 {
    let mut c = 0xffff_ffffu32;
    for &b in data {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xedb8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

fn chunk(out: &mut Vec<u8>, kind: &[u8], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    let mut c = kind.to_vec();
    c.extend_from_slice(data);
    out.extend_from_slice(&c);
    out.extend_from_slice(&crc32(&c).to_be_bytes());
}

fn png(rgb: &[u8], w: usize, h: usize) -> Vec<u8> {
    let mut raw = Vec::new();
    for y in 0..h {
        raw.push(0);
        raw.extend_from_slice(&rgb[y * w * 3..(y + 1) * w * 3]);
    }
    let mut z = vec![0x78, 0x01];
    for (i, blk) in raw.chunks(65535).enumerate() {
        let last = (i + 1) * 65535 >= raw.len();
        z.push(last as u8);
        z.extend_from_slice(&(blk.len() as u16).to_le_bytes());
        z.extend_from_slice(&(!(blk.len() as u16)).to_le_bytes());
        z.extend_from_slice(blk);
    }
    let (mut a, mut b) = (1u32, 0u32);
    for &x in &raw {
        a = (a + x as u32) % 65521;
        b = (b + a) % 65521;
    }
    z.extend_from_slice(&((b << 16) | a).to_be_bytes());
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&(w as u32).to_be_bytes());
    ihdr.extend_from_slice(&(h as u32).to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    chunk(&mut out, b"IHDR", &ihdr);
    chunk(&mut out, b"IDAT", &z);
    chunk(&mut out, b"IEND", &[]);
    out
}

/// The in-process rig, keeping a copy of the render state at each phase of the episode.
struct Shots {
    rig: LocalRig,
    arm: usize,
    shots: Vec<(&'static str, RenderState)>,
}

impl Shots {
    fn take(&mut self, name: &'static str) {
        if !self.shots.iter().any(|(n, _)| *n == name) {
            self.shots.push((name, self.rig.world.render_state()));
        }
    }
}

impl RigIo for Shots {
    fn now(&mut self) -> f64 {
        self.rig.now()
    }
    fn wait_until(&mut self, t: f64) -> Result<(), SimError> {
        self.rig.wait_until(t)?;
        let w = &self.rig.world;
        let gt = w.ground_truth();
        let tip = w.render_state().arms[self.arm].1;
        let d = ((tip[0] - gt.flap_tip[0]).powi(2)
            + (tip[1] - gt.flap_tip[1]).powi(2)
            + (tip[2] - gt.flap_tip[2]).powi(2))
        .sqrt();
        let deg = w.flap_angle().to_degrees();
        let grasped = w.grasped_by().is_some();
        if d < 0.012 {
            self.take("approach");
        }
        if grasped {
            self.take("grasp");
        }
        if deg >= 30.0 {
            self.take("lift30");
        }
        if deg >= 70.0 {
            self.take("lift70");
        }
        Ok(())
    }
    fn force(&mut self) -> Option<[f64; 3]> {
        self.rig.force()
    }
    fn arm_fault(&mut self, arm: usize) -> bool {
        self.rig.arm_fault(arm)
    }
    fn servo(&mut self, arm: usize, q: [f64; 6], jaw: f64) -> Result<(), SimError> {
        self.rig.servo(arm, q, jaw)
    }
    fn scene(&mut self) -> Result<Scene, SimError> {
        self.rig.scene()
    }
}

/// `rgb` (`w`×`h`) enlarged `k` times, nearest pixel.
fn enlarge(rgb: &[u8], w: usize, h: usize, k: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(rgb.len() * k * k);
    for y in 0..h * k {
        for x in 0..w * k {
            let i = 3 * ((y / k) * w + x / k);
            out.extend_from_slice(&rgb[i..i + 3]);
        }
    }
    out
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let dir = args.next().unwrap_or_else(|| "/tmp".into());
    let seed = match args.next() {
        Some(s) => s.parse()?,
        None => 3,
    };
    std::fs::create_dir_all(&dir)?;
    let spec = EpisodeSpec {
        seed,
        ..Default::default()
    };
    let world = World::new(&WorldConfig::default(), &spec, &JudgeConfig::default());
    let cfg = ExpertConfig::default();
    let mut io = Shots {
        arm: cfg.arm.min(1),
        rig: LocalRig::new(world, &AtiConfig::default()),
        shots: Vec::new(),
    };
    io.take("flat");
    let report = run_expert(&mut io, seed, &cfg)?;
    io.take("hold");
    println!("seed {seed}: {report:?}");
    for (w, h) in [(640usize, 480usize), (128, 96)] {
        let mut r = Renderer::new(w as u32, h as u32, 40.0, default_eye());
        for (name, rs) in &io.shots {
            r.render(rs);
            std::fs::write(format!("{dir}/sim_{name}_{w}.png"), png(&r.rgb, w, h))?;
            if w < 320 {
                let big = enlarge(&r.rgb, w, h, 4);
                std::fs::write(
                    format!("{dir}/sim_{name}_{w}x4.png"),
                    png(&big, w * 4, h * 4),
                )?;
            }
            println!("{name}: flap {:.1}°", rs.flap_angle.to_degrees());
        }
        // Frame time: the first render draws the background, the rest reuse it; a flat
        // flap is cached with it, a lifting one (its angle changing every frame) is not.
        for phase in ["approach", "lift70"] {
            let Some((_, rs)) = io.shots.iter().find(|(n, _)| *n == phase) else {
                continue;
            };
            let mut rs = *rs;
            let mut r = Renderer::new(w as u32, h as u32, 40.0, default_eye());
            let t0 = Instant::now();
            r.render(&rs);
            let first = t0.elapsed();
            let n = 50u32;
            let t1 = Instant::now();
            for i in 0..n {
                if rs.flap_angle > 0.0 {
                    rs.flap_angle += 1e-4 * i as f64;
                }
                r.render(&rs);
            }
            let per = t1.elapsed() / n;
            println!(
                "{w}x{h} {phase}: first frame (with background) {first:?}, then {per:?} per frame"
            );
        }
    }
    Ok(())
}
