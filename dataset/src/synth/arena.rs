//! The synthetic arena: a large indoor hall (pale concrete floor, block walls, corrugated
//! roof with skylights, strip lights and a roof truss), a net cage around the flight area,
//! clutter along the walls, and the racing gates on their stands.
//!
//! A hand-written ray caster: the scene is a few dozen boxes and planes, and a general
//! renderer (or a GPU) would be far heavier than the few hundred lines this takes.
//!
//! Light (docs/DATA.md): each strip light is a point source whose intensity falls with
//! the angle from straight down (a quarter of it sideways, from the diffuser); direct
//! light falls off with the square of the distance and the cosine at the surface. The two
//! strongest lamps at a point cast shadows (gates, poles and clutter; the trusses hang
//! above the lamps), each tested from two points along the 1.4 m strip so that their
//! edges are soft. Light that bounces off the floor comes back as the irradiance the
//! floor below the point receives, times its albedo, weighted towards surfaces that
//! face down. In daylight the sky adds a term from the roof as well.

use nalgebra::Vector3;
use rand::Rng;

use super::lighting::{BANKS, LightState};
use super::variety::{Dressing, GateLook, HallLook, NetPanel, Poster};
use crate::sequence::GateGeometry;

pub type V3 = Vector3<f32>;

/// Hall interior, metres: x in [-HALL_X, HALL_X], y in [-HALL_Y, HALL_Y], z in [0, HALL_Z].
pub const HALL_X: f32 = 14.0;
pub const HALL_Y: f32 = 10.0;
pub const HALL_Z: f32 = 8.0;
/// The net cage around the flight area.
pub const CAGE_X: f32 = 10.0;
pub const CAGE_Y: f32 = 7.0;
pub const CAGE_Z: f32 = 6.0;
const TRUSS_Z: f32 = 6.6;
const LAMP_Z: f32 = 6.2;

/// A gate as the renderer sees it.
#[derive(Debug, Clone, Copy)]
pub struct GateShape {
    pub centre: V3,
    pub yaw: f32,
    pub inner_half: f32,
    pub outer_half: f32,
}

impl GateShape {
    /// A gate of `geometry` at `centre`, its opening facing `yaw`.
    pub fn new(geometry: &GateGeometry, centre: V3, yaw: f32) -> Self {
        Self {
            centre,
            yaw,
            inner_half: (geometry.inner_size_m / 2.0) as f32,
            outer_half: (geometry.outer_size_m / 2.0) as f32,
        }
    }
}

/// An axis-aligned box (after an optional yaw about its centre).
#[derive(Debug, Clone, Copy)]
struct Boxy {
    centre: V3,
    half: V3,
    cos: f32,
    sin: f32,
    material: Material,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Material {
    Floor,
    Wall,
    Ceiling,
    Diffuse([f32; 3]),
    /// A strip light, by its index.
    Lamp(u8),
    /// A gate's frame; the index seeds its wear.
    GateFrame(u8),
    Metal,
    /// A print on a wall, by its index.
    Poster(u8),
}

/// A bounding box around a group of boxes, to skip the group in one test.
#[derive(Debug, Clone)]
struct Group {
    min: V3,
    max: V3,
    boxes: Vec<Boxy>,
}

impl Group {
    fn new(boxes: Vec<Boxy>) -> Self {
        let mut min = V3::repeat(f32::INFINITY);
        let mut max = V3::repeat(f32::NEG_INFINITY);
        for b in &boxes {
            // A yawed box fits in a square of its half-diagonal.
            let r = (b.half.x * b.half.x + b.half.y * b.half.y).sqrt();
            let h = V3::new(r, r, b.half.z);
            min = min.inf(&(b.centre - h));
            max = max.sup(&(b.centre + h));
        }
        Self { min, max, boxes }
    }
}

/// What a ray hit.
#[derive(Debug, Clone, Copy)]
struct Hit {
    t: f32,
    normal: V3,
    material: Material,
    /// Surface coordinates for textures (metres in the surface's own frame).
    uv: (f32, f32),
}

/// A lamp as a light source: intensity straight down at full output, its bank, its
/// output relative to a new tube and its colour.
#[derive(Debug, Clone, Copy)]
struct PointLight {
    position: V3,
    intensity: f32,
    bank: usize,
    output: f32,
    colour: [f32; 3],
}

/// Intensity straight down of each strip light at full output.
const LAMP_INTENSITY: f32 = 3.6;
/// Renderer version 2's lamps: the same intensity in every direction.
const VERSION2_LAMP_INTENSITY: f32 = 2.4;
/// A lit lamp's own radiance at full output.
const LAMP_RADIANCE: f32 = 40.0;
/// The nominal floor's mean albedo, for the light it throws back.
const FLOOR_ALBEDO: f32 = 0.6;
/// Half the length of a strip light, metres.
const LAMP_HALF_LENGTH: f32 = 0.7;

/// The lamp grid: five along x in each of three banks.
const LAMP_XS: [f32; 5] = [-10.0, -5.0, 0.0, 5.0, 10.0];
const LAMP_YS: [f32; BANKS] = [-6.0, 0.0, 6.0];
/// Strip lights in the hall.
pub const LAMPS: usize = LAMP_XS.len() * BANKS;

/// The hall with its fixed furniture; gates are added per layout.
#[derive(Debug, Clone)]
pub struct Arena {
    groups: Vec<Group>,
    /// What can shade a point from a lamp (clutter, by wall).
    occluders: Vec<Group>,
    lights: Vec<PointLight>,
    skylights: Vec<(f32, f32, f32, f32)>,
    windows: Vec<(f32, f32, f32, f32)>,
    gates: Vec<GateShape>,
    /// Each gate's pole and feet.
    stands: Vec<Group>,
    hall: HallLook,
    gate_look: GateLook,
    posters: Vec<Poster>,
    /// Spare gates lying flat on the floor (not on the track).
    spare_gates: Vec<GateShape>,
    /// The cage's four sides, then any nets hanging outside it.
    nets: Vec<NetPanel>,
}

impl Arena {
    /// Renderer version 3's hall; `rng` places the clutter (one arrangement per seed).
    pub fn new(rng: &mut impl Rng) -> Self {
        Self::dressed(rng, &Dressing::nominal())
    }

    /// The hall as `dressing` has it; `rng` places the clutter.
    pub fn dressed(rng: &mut impl Rng, dressing: &Dressing) -> Self {
        let mut truss = Vec::new();
        // Two trusses along x and four across y: top and bottom chords with posts.
        for &y in &[-4.0f32, 4.0] {
            for &z in &[TRUSS_Z, TRUSS_Z + 0.8] {
                truss.push(beam(V3::new(0.0, y, z), V3::new(HALL_X, 0.06, 0.06)));
            }
            let mut x = -HALL_X + 0.5;
            while x < HALL_X {
                truss.push(beam(V3::new(x, y, TRUSS_Z + 0.4), V3::new(0.03, 0.03, 0.4)));
                x += 1.4;
            }
        }
        for &x in &[-9.0f32, -3.0, 3.0, 9.0] {
            for &z in &[TRUSS_Z + 0.1, TRUSS_Z + 0.9] {
                truss.push(beam(V3::new(x, 0.0, z), V3::new(0.06, HALL_Y, 0.06)));
            }
            let mut y = -HALL_Y + 0.5;
            while y < HALL_Y {
                truss.push(beam(V3::new(x, y, TRUSS_Z + 0.5), V3::new(0.03, 0.03, 0.4)));
                y += 1.4;
            }
        }
        let mut lamps = Vec::new();
        let mut lights = Vec::new();
        for &x in &LAMP_XS {
            for (bank, &y) in LAMP_YS.iter().enumerate() {
                let i = lights.len();
                let ((dx, dy), output) = match &dressing.lamps {
                    Some(l) => (l.offsets[i], l.outputs[i]),
                    None => ((0.0, 0.0), 1.0),
                };
                let (x, y) = (x + dx, y + dy);
                lamps.push(Boxy {
                    centre: V3::new(x, y, LAMP_Z),
                    half: V3::new(LAMP_HALF_LENGTH, 0.06, 0.03),
                    cos: 1.0,
                    sin: 0.0,
                    material: Material::Lamp(i as u8),
                });
                lights.push(PointLight {
                    position: V3::new(x, y, LAMP_Z - 0.05),
                    intensity: LAMP_INTENSITY * output,
                    bank,
                    output,
                    colour: [1.0; 3],
                });
            }
        }
        // Tables, chairs, crates and shelves along the walls, outside the cage.
        let base_palette = [
            [0.55, 0.12, 0.08],
            [0.10, 0.12, 0.30],
            [0.25, 0.22, 0.18],
            [0.60, 0.58, 0.52],
            [0.08, 0.08, 0.09],
            [0.40, 0.30, 0.12],
        ];
        let palette: Vec<[f32; 3]> = base_palette
            .into_iter()
            .chain(dressing.props.palette.iter().copied())
            .collect();
        let mut clutter: [Vec<Boxy>; 4] = Default::default();
        for _ in 0..dressing.props.clutter {
            let side = rng.random_range(0..4);
            let along = rng.random_range(-0.9f32..0.9);
            let depth = rng.random_range(0.4f32..1.8);
            let (x, y) = match side {
                0 => (along * HALL_X, HALL_Y - depth),
                1 => (along * HALL_X, -HALL_Y + depth),
                2 => (HALL_X - depth, along * HALL_Y),
                _ => (-HALL_X + depth, along * HALL_Y),
            };
            let h = rng.random_range(0.25f32..1.1);
            let yaw: f32 = rng.random_range(-0.4f32..0.4);
            clutter[side].push(Boxy {
                centre: V3::new(x, y, h),
                half: V3::new(rng.random_range(0.2..0.9), rng.random_range(0.2..0.6), h),
                cos: yaw.cos(),
                sin: yaw.sin(),
                material: Material::Diffuse(palette[rng.random_range(0..palette.len())]),
            });
        }
        let skylights = [-9.0f32, -3.0, 3.0, 9.0]
            .iter()
            .flat_map(|&x| [(x - 1.2, -7.0, x + 1.2, -5.2), (x - 1.2, 2.2, x + 1.2, 4.0)])
            .collect();
        let windows = vec![(-12.0, 4.2, -6.0, 5.2), (2.0, 4.2, 8.0, 5.2)];
        // Each bank's tubes: a colour temperature between warm white and daylight.
        // Without a lamp look they are drawn after the clutter, as version 3 did.
        let bank_colours: [[f32; 3]; BANKS] = match &dressing.lamps {
            Some(l) => l.bank_temperatures.map(lamp_colour),
            None => std::array::from_fn(|_| lamp_colour(rng.random_range(0.0..1.0))),
        };
        for l in &mut lights {
            l.colour = bank_colours[l.bank];
        }
        let mut occluders: Vec<Group> = clutter.into_iter().map(Group::new).collect();
        occluders.extend(dressing.props.people.iter().map(person));
        let mut groups = vec![Group::new(truss), Group::new(lamps)];
        groups.extend(occluders.iter().cloned());
        groups.extend(
            dressing
                .props
                .posters
                .iter()
                .enumerate()
                .map(|(i, p)| Group::new(vec![poster_box(p, i)])),
        );
        // The team's spare gates are its track gates' kind.
        let spare_gates = dressing
            .props
            .spare_gates
            .iter()
            .map(|g| GateShape::new(&GateGeometry::default(), V3::new(g.x, g.y, g.z), g.yaw))
            .collect();
        let (transmission, glow) = dressing.props.cage_net;
        let mut nets = Vec::new();
        for (axis, lim, span) in [(0usize, CAGE_X, CAGE_Y), (1, CAGE_Y, CAGE_X)] {
            for side in [-lim, lim] {
                nets.push(NetPanel {
                    axis,
                    at: side,
                    span: (-span, span),
                    top: CAGE_Z,
                    transmission,
                    glow,
                });
            }
        }
        nets.extend(dressing.props.nets.iter().copied());
        Self {
            groups,
            occluders,
            lights,
            skylights,
            windows,
            gates: Vec::new(),
            stands: Vec::new(),
            hall: dressing.hall,
            gate_look: dressing.gates,
            posters: dressing.props.posters.clone(),
            spare_gates,
            nets,
        }
    }

    /// Stands the gates of a layout in the hall (replacing any before).
    pub fn set_gates(&mut self, gates: &[GateShape]) {
        self.gates = gates.to_vec();
        self.stands.clear();
        for g in gates {
            let mut stands = Vec::new();
            let bottom = g.centre.z - g.outer_half;
            let (c, s) = (g.yaw.cos(), g.yaw.sin());
            let look = &self.gate_look;
            let material = look.pole.map_or(Material::Metal, Material::Diffuse);
            if bottom > 0.0 {
                stands.push(Boxy {
                    centre: V3::new(g.centre.x, g.centre.y, bottom / 2.0),
                    half: V3::new(look.pole_half, look.pole_half, bottom / 2.0),
                    cos: c,
                    sin: s,
                    material,
                });
            }
            // Two crossed feet on the floor.
            for (fc, fs) in [(c, s), (-s, c)] {
                stands.push(Boxy {
                    centre: V3::new(g.centre.x, g.centre.y, 0.02),
                    half: V3::new(look.foot_half, 0.03, 0.02),
                    cos: fc,
                    sin: fs,
                    material,
                });
            }
            self.stands.push(Group::new(stands));
        }
    }

    fn trace(&self, o: &V3, d: &V3) -> Hit {
        let mut hit = self.hall(o, d);
        let inv = V3::new(1.0 / d.x, 1.0 / d.y, 1.0 / d.z);
        for group in self.groups.iter().chain(&self.stands) {
            if group.boxes.is_empty() || !aabb_hit(o, &inv, &group.min, &group.max, hit.t) {
                continue;
            }
            for b in &group.boxes {
                if let Some(h) = box_hit(b, o, d, hit.t) {
                    hit = h;
                }
            }
        }
        for (i, g) in self.gates.iter().enumerate() {
            if let Some(h) = gate_hit(g, o, d, hit.t, i as u8) {
                hit = h;
            }
        }
        for (i, g) in self.spare_gates.iter().enumerate() {
            if let Some(h) = flat_gate_hit(g, o, d, hit.t, 100 + i as u8) {
                hit = h;
            }
        }
        hit
    }

    /// The interior of the hall box: floor, walls or ceiling.
    fn hall(&self, o: &V3, d: &V3) -> Hit {
        let exit = |o: f32, d: f32, lim: f32, low: f32| {
            if d > 0.0 {
                (lim - o) / d
            } else if d < 0.0 {
                (low - o) / d
            } else {
                f32::INFINITY
            }
        };
        let tx = exit(o.x, d.x, HALL_X, -HALL_X);
        let ty = exit(o.y, d.y, HALL_Y, -HALL_Y);
        let tz = exit(o.z, d.z, HALL_Z, 0.0);
        let t = tx.min(ty).min(tz).max(0.0);
        let p = o + d * t;
        if tz <= tx && tz <= ty {
            if d.z < 0.0 {
                Hit {
                    t,
                    normal: V3::z(),
                    material: Material::Floor,
                    uv: (p.x, p.y),
                }
            } else {
                Hit {
                    t,
                    normal: -V3::z(),
                    material: Material::Ceiling,
                    uv: (p.x, p.y),
                }
            }
        } else if tx <= ty {
            let n = V3::new(-d.x.signum(), 0.0, 0.0);
            Hit {
                t,
                normal: n,
                material: Material::Wall,
                uv: (p.y + 50.0 * n.x, p.z),
            }
        } else {
            let n = V3::new(0.0, -d.y.signum(), 0.0);
            Hit {
                t,
                normal: n,
                material: Material::Wall,
                uv: (p.x + 50.0 * n.y, p.z),
            }
        }
    }

    /// Scene radiance along a ray under `light` (linear RGB; about 1.0 for a white
    /// wall under the hall's lamps at full light).
    ///
    /// `shadow_point` (-1 to 1) is where along each strip light the shadow test aims:
    /// callers spread it over a pixel's rays for soft shadow edges.
    pub fn radiance(&self, o: &V3, d: &V3, light: &Lit, shadow_point: f32) -> [f32; 3] {
        let hit = self.trace(o, d);
        let p = o + d * hit.t;
        let mut rgb = match self.emission(&hit, &p, &light.state) {
            Some(e) => e,
            None => {
                let albedo = self.albedo(&hit, &p);
                let e = self.irradiance(&p, &hit.normal, light, shadow_point);
                [albedo[0] * e[0], albedo[1] * e[1], albedo[2] * e[2]]
            }
        };
        // Nets: each crossing lets some light through and adds a little thread.
        for net in &self.nets {
            let axis = net.axis;
            let dd = d[axis];
            if dd.abs() < 1e-6 {
                continue;
            }
            let t = (net.at - o[axis]) / dd;
            if t <= 0.0 || t >= hit.t {
                continue;
            }
            let q = o + d * t;
            let other = q[1 - axis];
            if q.z < net.top && other > net.span.0 && other < net.span.1 {
                let e = self.irradiance_unshadowed(&q, &V3::z(), light);
                for (c, e) in rgb.iter_mut().zip(e) {
                    *c = *c * net.transmission + net.glow * e;
                }
            }
        }
        rgb
    }

    fn emission(&self, hit: &Hit, p: &V3, light: &LightState) -> Option<[f32; 3]> {
        // What the sky gives through glass: a bright day scaled by the daylight, and a
        // faint night glow.
        let glow = if light.version2_lamps { 0.0 } else { 0.0003 };
        let sky = |day: [f32; 3]| day.map(|c| c * (light.daylight + glow));
        match hit.material {
            Material::Lamp(i) => {
                let lamp = &self.lights[i as usize];
                if light.version2_lamps {
                    return Some([6.0, 6.0, 5.6].map(|c| c * light.banks[lamp.bank]));
                }
                // A tube that is off still shows its diffuser, dimly.
                let on = light.banks[lamp.bank] * LAMP_RADIANCE * lamp.output;
                Some(lamp.colour.map(|c| c * on + 0.02))
            }
            Material::Ceiling => self
                .skylights
                .iter()
                .any(|&(x0, y0, x1, y1)| p.x > x0 && p.x < x1 && p.y > y0 && p.y < y1)
                .then(|| sky([3.0, 3.2, 3.6])),
            Material::Wall => {
                let (a, z) = hit.uv;
                let a = a.rem_euclid(100.0) - 50.0;
                self.windows
                    .iter()
                    .any(|&(a0, z0, a1, z1)| a > a0 && a < a1 && z > z0 && z < z1)
                    .then(|| {
                        // Mullions every 1.5 m.
                        if (a.rem_euclid(1.5)) < 0.08 {
                            [0.05 * light.daylight; 3]
                        } else {
                            sky([1.6, 1.7, 1.9])
                        }
                    })
            }
            _ => None,
        }
    }

    fn albedo(&self, hit: &Hit, p: &V3) -> [f32; 3] {
        let (u, v) = hit.uv;
        let hall = &self.hall;
        match hit.material {
            Material::Floor => {
                let k = hall.stain_scale;
                let stain = 0.82 + 0.18 * fbm(u * k, v * k);
                let grain = 0.96 + 0.08 * value_noise(u * 9.0, v * 9.0);
                let slab = hall.slab_m;
                let seam = if u.rem_euclid(slab) < 0.02 || v.rem_euclid(slab) < 0.02 {
                    0.6
                } else {
                    1.0
                };
                // Tape lines of an old court.
                let (tx, ty) = hall.tape_at;
                match hall.tape {
                    Some(tape) if (u.abs() - tx).abs() < 0.04 || (v.abs() - ty).abs() < 0.04 => {
                        tape
                    }
                    _ => {
                        let g = hall.floor_grey * stain * grain * seam;
                        hall.floor_tint.map(|t| g * t)
                    }
                }
            }
            Material::Wall => {
                let a = u.rem_euclid(100.0);
                if v < hall.cladding_z {
                    // Concrete blocks, staggered rows.
                    let (bw, bh) = hall.block_m;
                    let row = (v / bh).floor();
                    let shift = if row as i32 % 2 == 0 { 0.0 } else { bw / 2.0 };
                    let joint = (v.rem_euclid(bh) < 0.015) || ((a + shift).rem_euclid(bw) < 0.015);
                    let g = if joint {
                        0.35
                    } else {
                        hall.wall_grey * (0.9 + 0.1 * value_noise(a * 2.5, v * 5.0))
                    };
                    // A door every few metres.
                    if a.rem_euclid(hall.door_every_m) < 1.8 && v < 2.4 {
                        [0.20, 0.22, 0.25]
                    } else {
                        hall.wall_tint.map(|t| g * t)
                    }
                } else {
                    // Corrugated cladding.
                    let rib = 0.5 + 0.5 * (a * std::f32::consts::TAU / 0.25).sin();
                    let g = hall.cladding_grey + 0.08 * rib;
                    [g * 0.95, g, g * 1.05]
                }
            }
            Material::Ceiling => {
                let rib = 0.5 + 0.5 * (u * std::f32::consts::TAU / 0.3).sin();
                let g = hall.ceiling_grey + 0.1 * rib;
                [g, g, g]
            }
            Material::Diffuse(c) => {
                let n = 0.9 + 0.1 * value_noise(p.x * 3.0 + p.z, p.y * 3.0);
                [c[0] * n, c[1] * n, c[2] * n]
            }
            Material::Metal => [0.35, 0.36, 0.38],
            Material::Lamp(_) => [0.9, 0.9, 0.9],
            Material::GateFrame(i) => gate_albedo(u, v, &self.gate_look, i),
            Material::Poster(i) => poster_albedo(&self.posters[i as usize], u, v),
        }
    }

    /// Light falling on a surface: the lamps (the two strongest shadowed when `light`
    /// asks for shadows), their bounce off the floor, and daylight's sky term.
    fn irradiance(&self, p: &V3, n: &V3, light: &Lit, shadow_point: f32) -> [f32; 3] {
        if !light.shadows {
            return self.irradiance_unshadowed(p, n, light);
        }
        let mut e = light.indirect(p, n);
        // The two strongest lamps, kept aside to test for shadow.
        let mut strongest: [(f32, usize); 2] = [(0.0, usize::MAX); 2];
        for (i, l) in self.lights.iter().enumerate() {
            let c = self.direct(l, p, n, &light.state);
            if c <= 0.0 {
                continue;
            }
            // What drops out of the two strongest is lit unshadowed.
            let dropped = if c > strongest[0].0 {
                let d = strongest[1];
                strongest[1] = strongest[0];
                strongest[0] = (c, i);
                d
            } else if c > strongest[1].0 {
                std::mem::replace(&mut strongest[1], (c, i))
            } else {
                (c, i)
            };
            if dropped.1 != usize::MAX {
                self.add_lamp(&mut e, &self.lights[dropped.1], dropped.0, &light.state);
            }
        }
        let from = p + n * 2e-3;
        for (c, i) in strongest {
            if i == usize::MAX {
                continue;
            }
            let l = &self.lights[i];
            let aim = l.position + V3::new(shadow_point * LAMP_HALF_LENGTH, 0.0, 0.0);
            if !self.shadowed(&from, &aim) {
                self.add_lamp(&mut e, l, c, &light.state);
            }
        }
        e
    }

    fn irradiance_unshadowed(&self, p: &V3, n: &V3, light: &Lit) -> [f32; 3] {
        let mut e = light.indirect(p, n);
        for l in &self.lights {
            let c = self.direct(l, p, n, &light.state);
            if c > 0.0 {
                self.add_lamp(&mut e, l, c, &light.state);
            }
        }
        e
    }

    fn add_lamp(&self, e: &mut [f32; 3], l: &PointLight, c: f32, light: &LightState) {
        if light.version2_lamps {
            e.iter_mut().for_each(|e| *e += c);
            return;
        }
        for (e, k) in e.iter_mut().zip(l.colour) {
            *e += c * k;
        }
    }

    /// One lamp's direct irradiance at `p` (facing `n`), unshadowed.
    fn direct(&self, l: &PointLight, p: &V3, n: &V3, light: &LightState) -> f32 {
        let out = light.banks[l.bank];
        if out <= 0.0 {
            return 0.0;
        }
        let to = l.position - p;
        let d2 = to.norm_squared();
        let d = d2.sqrt();
        let cos_surface = n.dot(&to) / d;
        if cos_surface <= 0.0 {
            return 0.0;
        }
        // Strongest straight down, a quarter of it sideways, none straight up.
        if light.version2_lamps {
            return VERSION2_LAMP_INTENSITY * out * cos_surface / d2;
        }
        let down = to.z / d;
        let profile = if down >= 0.0 {
            0.25 + 0.75 * down
        } else {
            0.25 * (1.0 + down).powi(3)
        };
        l.intensity * out * profile * cos_surface / d2
    }

    /// The hall under `state`: the light on the floor tabulated for the bounce.
    /// Renderer version 2's lamps have no bounce: the table is left empty.
    pub fn lit(&self, state: LightState, shadows: bool) -> Lit {
        let (nx, ny) = (FLOOR_CELLS_X + 1, FLOOR_CELLS_Y + 1);
        if state.version2_lamps {
            return Lit {
                state,
                shadows,
                floor: Vec::new(),
                floor_albedo: FLOOR_ALBEDO,
            };
        }
        let mut floor = Vec::with_capacity(nx * ny);
        for j in 0..ny {
            for i in 0..nx {
                let below = V3::new(
                    -HALL_X + 2.0 * HALL_X * i as f32 / FLOOR_CELLS_X as f32,
                    -HALL_Y + 2.0 * HALL_Y * j as f32 / FLOOR_CELLS_Y as f32,
                    0.0,
                );
                let mut e = [0.0f32; 3];
                for l in &self.lights {
                    let c = self.direct(l, &below, &V3::z(), &state);
                    if c > 0.0 {
                        self.add_lamp(&mut e, l, c, &state);
                    }
                }
                floor.push(e);
            }
        }
        Lit {
            state,
            shadows,
            floor,
            // x / x is exactly 1: the nominal hall keeps renderer version 3's bounce.
            floor_albedo: FLOOR_ALBEDO * (self.hall.floor_grey / HallLook::NOMINAL.floor_grey),
        }
    }

    /// Whether something stands between `p` and the lamp point `lamp`.
    fn shadowed(&self, p: &V3, lamp: &V3) -> bool {
        let to = lamp - p;
        let t_max = to.norm();
        let d = to / t_max;
        for g in &self.gates {
            if gate_hit(g, p, &d, t_max, 0).is_some() {
                return true;
            }
        }
        let inv = V3::new(1.0 / d.x, 1.0 / d.y, 1.0 / d.z);
        for group in self.occluders.iter().chain(&self.stands) {
            if group.boxes.is_empty() || !aabb_hit(p, &inv, &group.min, &group.max, t_max) {
                continue;
            }
            if group
                .boxes
                .iter()
                .any(|b| box_hit(b, p, &d, t_max).is_some())
            {
                return true;
            }
        }
        false
    }
}

/// Cells of the floor's light table (0.25 m).
const FLOOR_CELLS_X: usize = 112;
const FLOOR_CELLS_Y: usize = 80;

/// The light a frame is rendered under: the lamps and sky, whether lamps cast shadows,
/// and the direct light on the floor (a grid over the hall) for the bounce.
#[derive(Debug, Clone)]
pub struct Lit {
    pub state: LightState,
    pub shadows: bool,
    floor: Vec<[f32; 3]>,
    floor_albedo: f32,
}

impl Lit {
    /// Light that does not come straight from a lamp: the floor's bounce (what the floor
    /// below receives, times its albedo, mostly onto surfaces facing down or sideways)
    /// and in daylight the sky through the roof.
    fn indirect(&self, p: &V3, n: &V3) -> [f32; 3] {
        let sky = self.state.daylight * (0.22 + 0.18 * n.z);
        if self.floor.is_empty() {
            return [sky; 3];
        }
        let fx = ((p.x + HALL_X) / (2.0 * HALL_X) * FLOOR_CELLS_X as f32)
            .clamp(0.0, FLOOR_CELLS_X as f32 - 1e-3);
        let fy = ((p.y + HALL_Y) / (2.0 * HALL_Y) * FLOOR_CELLS_Y as f32)
            .clamp(0.0, FLOOR_CELLS_Y as f32 - 1e-3);
        let (i, j) = (fx as usize, fy as usize);
        let (ax, ay) = (fx - i as f32, fy - j as f32);
        let row = FLOOR_CELLS_X + 1;
        let at = |i: usize, j: usize| self.floor[j * row + i];
        let (a, b, c, d) = (at(i, j), at(i + 1, j), at(i, j + 1), at(i + 1, j + 1));
        let facing = self.floor_albedo * (0.35 - 0.25 * n.z);
        std::array::from_fn(|k| {
            let top = a[k] + ax * (b[k] - a[k]);
            let bottom = c[k] + ax * (d[k] - c[k]);
            (top + ay * (bottom - top)) * facing + sky
        })
    }
}

/// A fluorescent or LED tube's colour for `t` in [0, 1]: warm white (about 3,000 K) to
/// daylight (about 6,500 K), green normalised to 1.
fn lamp_colour(t: f32) -> [f32; 3] {
    const WARM: [f32; 3] = [1.18, 1.0, 0.62];
    const COOL: [f32; 3] = [0.92, 1.0, 1.08];
    std::array::from_fn(|c| WARM[c] + t * (COOL[c] - WARM[c]))
}

/// Black frame with white chequered corners, a white badge on the top bar and white
/// rules along the inner edge, as `look` has them; `wear` seeds the scuffs.
fn gate_albedo(a: f32, b: f32, look: &GateLook, wear: u8) -> [f32; 3] {
    let (aa, ba) = (a.abs(), b.abs());
    let white = if aa > 0.75 && ba > 0.75 {
        // Corner squares of the 0.3 m border, in checks.
        let check = 0.3 / look.checks as f32;
        let ci = ((a + 1.05) / check).floor() as i32;
        let cj = ((b + 1.05) / check).floor() as i32;
        (ci + cj) % 2 == 0
    } else {
        (look.badge && b > 0.82 && b < 0.98 && aa < 0.35)
            || (aa < 0.75 && (ba - 0.78).abs() < look.rule)
            || (ba < 0.75 && (aa - 0.78).abs() < look.rule)
    };
    let paint = if white { look.white } else { look.black };
    if look.wear <= 0.0 {
        return paint;
    }
    // Scuffs: blotches that pull the paint towards a dusty grey.
    let seed = wear as f32 * 17.3;
    let scuff = value_noise(a * 7.0 + seed, b * 7.0 - seed).powi(3) * look.wear;
    paint.map(|c| c + scuff * (0.3 - c))
}

/// A wall print's two colours in its pattern (`u`, `v` about its centre, metres).
fn poster_albedo(p: &Poster, u: f32, v: f32) -> [f32; 3] {
    let cell = |x: f32| (x / p.scale).floor() as i32;
    let first = match p.pattern {
        0 => cell(u) % 2 == 0,
        1 => (cell(u) + cell(v)) % 2 == 0,
        _ => v.abs() < p.half.1 * 0.3,
    };
    p.colours[usize::from(!first)]
}

/// Someone standing: legs, body and head, clothed as drawn.
fn person(p: &super::variety::Person) -> Group {
    let (c, s) = (p.yaw.cos(), p.yaw.sin());
    let part = |z: f32, half: V3, colour: [f32; 3]| Boxy {
        centre: V3::new(p.x, p.y, z),
        half,
        cos: c,
        sin: s,
        material: Material::Diffuse(colour),
    };
    let legs = p.height * 0.47;
    let body = p.height * 0.38;
    let head = p.height - legs - body;
    Group::new(vec![
        part(legs / 2.0, V3::new(0.12, 0.18, legs / 2.0), p.trousers),
        part(legs + body / 2.0, V3::new(0.13, 0.23, body / 2.0), p.shirt),
        part(
            legs + body + head / 2.0,
            V3::new(0.1, 0.09, head / 2.0),
            [0.45, 0.32, 0.25],
        ),
    ])
}

/// A print as a thin box on its wall.
fn poster_box(p: &Poster, i: usize) -> Boxy {
    const THICK: f32 = 0.01;
    let (centre, half) = match p.wall {
        0 => (
            V3::new(p.along, HALL_Y - THICK - 1e-3, p.z),
            V3::new(p.half.0, THICK, p.half.1),
        ),
        1 => (
            V3::new(p.along, -HALL_Y + THICK + 1e-3, p.z),
            V3::new(p.half.0, THICK, p.half.1),
        ),
        2 => (
            V3::new(HALL_X - THICK - 1e-3, p.along, p.z),
            V3::new(THICK, p.half.0, p.half.1),
        ),
        _ => (
            V3::new(-HALL_X + THICK + 1e-3, p.along, p.z),
            V3::new(THICK, p.half.0, p.half.1),
        ),
    };
    Boxy {
        centre,
        half,
        cos: 1.0,
        sin: 0.0,
        material: Material::Poster(i as u8),
    }
}

fn beam(centre: V3, half: V3) -> Boxy {
    Boxy {
        centre,
        half,
        cos: 1.0,
        sin: 0.0,
        material: Material::Metal,
    }
}

fn aabb_hit(o: &V3, inv: &V3, min: &V3, max: &V3, t_max: f32) -> bool {
    let mut t0 = 0.0f32;
    let mut t1 = t_max;
    for i in 0..3 {
        let a = (min[i] - o[i]) * inv[i];
        let b = (max[i] - o[i]) * inv[i];
        t0 = t0.max(a.min(b));
        t1 = t1.min(a.max(b));
    }
    t0 <= t1
}

fn box_hit(b: &Boxy, o: &V3, d: &V3, t_max: f32) -> Option<Hit> {
    // Into the box's frame (yaw about z).
    let rel = o - b.centre;
    let lo = V3::new(
        b.cos * rel.x + b.sin * rel.y,
        -b.sin * rel.x + b.cos * rel.y,
        rel.z,
    );
    let ld = V3::new(b.cos * d.x + b.sin * d.y, -b.sin * d.x + b.cos * d.y, d.z);
    let mut t0 = 1e-4f32;
    let mut t1 = t_max;
    let mut axis = 0;
    let mut sign = 1.0f32;
    for i in 0..3 {
        let inv = 1.0 / ld[i];
        let mut a = (-b.half[i] - lo[i]) * inv;
        let mut c = (b.half[i] - lo[i]) * inv;
        let mut s = -1.0;
        if a > c {
            std::mem::swap(&mut a, &mut c);
            s = 1.0;
        }
        if a > t0 {
            t0 = a;
            axis = i;
            sign = s;
        }
        t1 = t1.min(c);
        if t0 > t1 {
            return None;
        }
    }
    if t0 >= t_max || t0 <= 1e-4 {
        return None;
    }
    let mut ln = V3::zeros();
    ln[axis] = sign;
    let normal = V3::new(
        b.cos * ln.x - b.sin * ln.y,
        b.sin * ln.x + b.cos * ln.y,
        ln.z,
    );
    let p = lo + ld * t0;
    Some(Hit {
        t: t0,
        normal,
        material: b.material,
        uv: (p.x + p.y, p.z),
    })
}

fn gate_hit(g: &GateShape, o: &V3, d: &V3, t_max: f32, wear: u8) -> Option<Hit> {
    let (c, s) = (g.yaw.cos(), g.yaw.sin());
    let n = V3::new(c, s, 0.0);
    let dn = d.dot(&n);
    if dn.abs() < 1e-6 {
        return None;
    }
    let t = (g.centre - o).dot(&n) / dn;
    if t <= 1e-4 || t >= t_max {
        return None;
    }
    let q = o + d * t - g.centre;
    let a = -s * q.x + c * q.y;
    let b = q.z;
    let (aa, ba) = (a.abs(), b.abs());
    if aa > g.outer_half || ba > g.outer_half || (aa < g.inner_half && ba < g.inner_half) {
        return None;
    }
    Some(Hit {
        t,
        normal: if dn > 0.0 { -n } else { n },
        material: Material::GateFrame(wear),
        // Seen from behind the pattern is mirrored, as on a real gate.
        uv: (a * 1.05 / g.outer_half, b * 1.05 / g.outer_half),
    })
}

/// A gate lying flat at height `g.centre.z`, its top face up.
fn flat_gate_hit(g: &GateShape, o: &V3, d: &V3, t_max: f32, wear: u8) -> Option<Hit> {
    if d.z.abs() < 1e-6 {
        return None;
    }
    let t = (g.centre.z - o.z) / d.z;
    if t <= 1e-4 || t >= t_max {
        return None;
    }
    let q = o + d * t - g.centre;
    let (c, s) = (g.yaw.cos(), g.yaw.sin());
    let a = c * q.x + s * q.y;
    let b = -s * q.x + c * q.y;
    let (aa, ba) = (a.abs(), b.abs());
    if aa > g.outer_half || ba > g.outer_half || (aa < g.inner_half && ba < g.inner_half) {
        return None;
    }
    Some(Hit {
        t,
        normal: if d.z < 0.0 { V3::z() } else { -V3::z() },
        material: Material::GateFrame(wear),
        uv: (a * 1.05 / g.outer_half, b * 1.05 / g.outer_half),
    })
}

/// Integer-lattice value noise in [0, 1].
fn value_noise(x: f32, y: f32) -> f32 {
    let (xi, yi) = (x.floor(), y.floor());
    let (fx, fy) = (x - xi, y - yi);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let (xi, yi) = (xi as i32, yi as i32);
    let h = |i: i32, j: i32| lattice(i, j);
    let top = h(xi, yi) * (1.0 - sx) + h(xi + 1, yi) * sx;
    let bottom = h(xi, yi + 1) * (1.0 - sx) + h(xi + 1, yi + 1) * sx;
    top * (1.0 - sy) + bottom * sy
}

fn lattice(i: i32, j: i32) -> f32 {
    let mut h = (i as u32).wrapping_mul(0x8da6_b343) ^ (j as u32).wrapping_mul(0xd816_3841);
    h ^= h >> 13;
    h = h.wrapping_mul(0x85eb_ca6b);
    h ^= h >> 16;
    (h & 0xffff) as f32 / 65535.0
}

fn fbm(x: f32, y: f32) -> f32 {
    0.5 * value_noise(x, y)
        + 0.3 * value_noise(x * 2.1 + 7.0, y * 2.1)
        + 0.2 * value_noise(x * 4.3, y * 4.3 + 3.0)
}

#[cfg(test)]
mod tests {
    use super::super::lighting::LightingMode;
    use super::*;
    use rand::SeedableRng;

    fn arena_with_gate() -> Arena {
        let mut a = Arena::new(&mut rand_chacha::ChaCha8Rng::seed_from_u64(1));
        a.set_gates(&[GateShape {
            centre: V3::new(5.0, 0.0, 2.0),
            yaw: 0.0,
            inner_half: 0.75,
            outer_half: 1.05,
        }]);
        a
    }

    #[test]
    fn rays_hit_frame_not_opening() {
        let a = arena_with_gate();
        let o = V3::new(0.0, 0.0, 2.0);
        // Through the opening: whatever stands beyond the gate.
        let through = a.trace(&o, &V3::x());
        assert!(!matches!(through.material, Material::GateFrame(_)));
        assert!(through.t > 5.0 && through.t <= HALL_X + 1e-3);
        // At the border (0.9 m to the side).
        let d = V3::new(5.0, 0.9, 0.0).normalize();
        let h = a.trace(&o, &d);
        assert!(matches!(h.material, Material::GateFrame(_)));
        assert!(h.normal.x < 0.0, "normal faces the camera");
    }

    #[test]
    fn floor_and_ceiling() {
        let a = arena_with_gate();
        let o = V3::new(-3.0, 2.0, 1.5);
        assert_eq!(a.trace(&o, &-V3::z()).material, Material::Floor);
        let up = a.trace(&o, &V3::new(0.01, 0.013, 1.0).normalize());
        assert!(matches!(
            up.material,
            Material::Ceiling | Material::Metal | Material::Lamp(_)
        ));
    }

    #[test]
    fn gate_is_dark_and_markings_are_bright() {
        let look = &GateLook::NOMINAL;
        assert!(gate_albedo(0.0, -0.9, look, 0)[0] < 0.1);
        assert!(gate_albedo(0.0, 0.9, look, 0)[0] > 0.8);
        let corner: Vec<f32> = (0..4)
            .map(|i| gate_albedo(0.8 + 0.075 * i as f32, 0.8, look, 0)[0])
            .collect();
        assert!(corner.iter().any(|&c| c > 0.8) && corner.iter().any(|&c| c < 0.1));
    }

    fn full(a: &Arena, shadows: bool) -> Lit {
        a.lit(LightState::at(100.0, LightingMode::Night), shadows)
    }

    #[test]
    fn lamps_light_the_floor_below_them() {
        let a = arena_with_gate();
        let lit = full(&a, true);
        let below = a.irradiance(&V3::new(0.0, 0.0, 0.0), &V3::z(), &lit, 0.0)[1];
        let corner = a.irradiance(&V3::new(13.5, 9.5, 0.0), &V3::z(), &lit, 0.0)[1];
        assert!(below > 2.0 * corner, "{below} {corner}");
        assert!(below > 0.2 && below < 2.0, "{below}");
    }

    #[test]
    fn a_gate_shadows_the_floor_behind_it_from_its_lamp() {
        // A gate facing along y, 1 m beside the lamp at (5, 0): its bottom bar
        // (z 2.95 to 3.25) shades the floor about 2 m from below the lamp.
        let mut a = Arena::new(&mut rand_chacha::ChaCha8Rng::seed_from_u64(1));
        a.set_gates(&[GateShape {
            centre: V3::new(5.0, 1.0, 4.0),
            yaw: std::f32::consts::FRAC_PI_2,
            inner_half: 0.75,
            outer_half: 1.05,
        }]);
        let floor = |p: V3, shadows| a.irradiance(&p, &V3::z(), &full(&a, shadows), 0.0)[1];
        let shaded = V3::new(5.0, 6.15 / (6.15 - 3.1), 0.0);
        let open = V3::new(5.0, -2.0, 0.0);
        assert!(floor(shaded, true) < 0.9 * floor(shaded, false));
        assert!((floor(open, true) - floor(open, false)).abs() < 1e-5);
    }

    #[test]
    fn distractors_stand_where_drawn_and_dressing_changes_the_materials() {
        use super::super::variety::{Person, Props, SpareGate};
        let mut dressing = Dressing::nominal();
        dressing.props = Props {
            clutter: 0,
            posters: vec![Poster {
                wall: 2,
                along: 0.0,
                z: 2.0,
                half: (1.0, 0.5),
                colours: [[0.8, 0.1, 0.1], [0.1, 0.1, 0.8]],
                pattern: 0,
                scale: 0.2,
            }],
            people: vec![Person {
                x: 12.0,
                y: 5.0,
                yaw: 0.0,
                height: 1.8,
                shirt: [0.1, 0.6, 0.1],
                trousers: [0.1, 0.1, 0.1],
            }],
            spare_gates: vec![SpareGate {
                x: -12.0,
                y: 0.0,
                z: 0.02,
                yaw: 0.3,
            }],
            ..Props::nominal()
        };
        dressing.hall.floor_grey = 0.3;
        let a = Arena::dressed(&mut rand_chacha::ChaCha8Rng::seed_from_u64(1), &dressing);
        let o = V3::new(0.0, 0.0, 2.0);
        assert!(matches!(
            a.trace(&o, &V3::x()).material,
            Material::Poster(0)
        ));
        let to_person = (V3::new(12.0, 5.0, 1.2) - o).normalize();
        assert!(matches!(
            a.trace(&o, &to_person).material,
            Material::Diffuse(_)
        ));
        // On the spare gate's frame (0.9 m from its centre), not through its opening.
        let frame = (V3::new(-12.0 + 0.9 * 0.3f32.cos(), 0.9 * 0.3f32.sin(), 0.02) - o).normalize();
        assert!(matches!(
            a.trace(&o, &frame).material,
            Material::GateFrame(100)
        ));
        let opening = (V3::new(-12.0, 0.0, 0.0) - o).normalize();
        assert_eq!(a.trace(&o, &opening).material, Material::Floor);
        // A darker floor reflects less: its albedo and its bounce.
        let nominal = Arena::new(&mut rand_chacha::ChaCha8Rng::seed_from_u64(1));
        let down = -V3::z();
        let grey = |a: &Arena| a.albedo(&a.trace(&V3::new(1.3, 1.7, 2.0), &down), &V3::zeros())[1];
        assert!(grey(&a) < 0.6 * grey(&nominal));
        let up = V3::new(0.0, 0.0, -1.0);
        let bounce = |a: &Arena| full(a, false).indirect(&V3::new(0.0, 0.0, 1.0), &up)[1];
        assert!(bounce(&a) < 0.6 * bounce(&nominal));
    }

    #[test]
    fn a_dead_lamp_gives_no_light_and_shows_dark() {
        let mut dressing = Dressing::nominal();
        let mut outputs = vec![1.0; LAMPS];
        // The centre bank's middle lamp, at (0, 0).
        outputs[7] = 0.0;
        dressing.lamps = Some(super::super::variety::LampLook {
            offsets: vec![(0.0, 0.0); LAMPS],
            outputs,
            bank_temperatures: [0.5; 3],
        });
        let dead = Arena::dressed(&mut rand_chacha::ChaCha8Rng::seed_from_u64(1), &dressing);
        let live = Arena::new(&mut rand_chacha::ChaCha8Rng::seed_from_u64(1));
        let below = |a: &Arena| a.irradiance(&V3::zeros(), &V3::z(), &full(a, false), 0.0)[1];
        assert!(
            below(&dead) < 0.8 * below(&live),
            "{} {}",
            below(&dead),
            below(&live)
        );
        let o = V3::new(0.0, 0.0, 2.0);
        assert!(dead.radiance(&o, &V3::z(), &full(&dead, false), 0.0)[1] < 0.1);
        assert!(live.radiance(&o, &V3::z(), &full(&live, false), 0.0)[1] > 10.0);
    }

    #[test]
    fn night_switches_off_the_sky_and_dark_banks_darken_their_side() {
        let a = arena_with_gate();
        let day = a.lit(LightState::at(100.0, LightingMode::Daylight), false);
        let up = V3::new(0.01, 0.013, 1.0).normalize();
        // Looking up through a skylight (x 1.8 to 4.2, y 2.2 to 4), between trusses.
        let o = V3::new(2.3, 3.1, 1.0);
        let night = full(&a, false);
        assert!(a.radiance(&o, &up, &day, 0.0)[2] > 10.0 * a.radiance(&o, &up, &night, 0.0)[2]);
        let ten = a.lit(LightState::at(10.0, LightingMode::Night), false);
        let north = a.irradiance(&V3::new(0.0, 8.0, 0.0), &V3::z(), &ten, 0.0)[1];
        let centre = a.irradiance(&V3::new(0.0, 0.0, 0.0), &V3::z(), &ten, 0.0)[1];
        assert!(centre > 4.0 * north, "{centre} {north}");
    }
}
