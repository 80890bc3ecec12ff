//! Domain randomisation: what changes from one layout to the next, as between the days a
//! real hall is flown in and the halls a team races in. Each layout draws its hall's
//! dressing (floor, walls, roof, lamps, nets, clutter and distractors, the gates' look)
//! and its camera's sensor from the ranges below; each recorded sequence draws its
//! camera's calibration, which it writes into `sequence.toml` (one calibration per
//! recording is what the format holds, and the labels are computed with it). The ranges
//! are stated in docs/DATA.md ("Variety").
//!
//! Draws come from their own streams, so turning variety on or off leaves the flights
//! and the noise of every frame where they were.

use gatelight_vision::camera::{Extrinsics, KannalaBrandt};
use nalgebra::{UnitQuaternion, Vector3};
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::arena::{CAGE_X, CAGE_Y, HALL_X, HALL_Y, LAMPS};
use super::lighting::BANKS;
use super::sensor::SensorModel;

/// Which parts of the world are drawn anew per layout (per recording for the camera).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Variety {
    /// Floor, walls and roof: albedo, tint, texture scale, tape lines, doors.
    pub hall: bool,
    /// Lamps: positions, dead tubes, ageing, each bank's colour.
    pub lamps: bool,
    /// Clutter and distractors: crates, posters, people, spare gates on the floor,
    /// hanging nets.
    pub distractors: bool,
    /// The gates' look: corner checks, badge, rules, paint, wear, pole.
    pub gates: bool,
    /// The camera's calibration (intrinsics and mount) around the lab's.
    pub camera: bool,
    /// The sensor: sensitivity, read and row noise, hot pixels, gamma.
    pub sensor: bool,
}

/// The parts, in the order `--variety` names them.
pub const VARIETY_PARTS: [&str; 6] = ["hall", "lamps", "distractors", "gates", "camera", "sensor"];

impl Variety {
    pub const ALL: Self = Self {
        hall: true,
        lamps: true,
        distractors: true,
        gates: true,
        camera: true,
        sensor: true,
    };
    pub const NONE: Self = Self {
        hall: false,
        lamps: false,
        distractors: false,
        gates: false,
        camera: false,
        sensor: false,
    };

    /// `all`, `none`, or a comma-separated list of [`VARIETY_PARTS`].
    pub fn parse(list: &str) -> Result<Self, String> {
        match list.trim() {
            "all" => return Ok(Self::ALL),
            "none" => return Ok(Self::NONE),
            _ => {}
        }
        let mut v = Self::NONE;
        for part in list.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let i = VARIETY_PARTS
                .iter()
                .position(|p| *p == part)
                .ok_or_else(|| {
                    format!(
                        "unknown variety part `{part}` (all, none, or a list of {})",
                        VARIETY_PARTS.join(", ")
                    )
                })?;
            *v.flags_mut()[i] = true;
        }
        Ok(v)
    }

    /// Each part's switch, in [`VARIETY_PARTS`]' order.
    fn flags_mut(&mut self) -> [&mut bool; VARIETY_PARTS.len()] {
        [
            &mut self.hall,
            &mut self.lamps,
            &mut self.distractors,
            &mut self.gates,
            &mut self.camera,
            &mut self.sensor,
        ]
    }
}

impl Default for Variety {
    fn default() -> Self {
        Self::ALL
    }
}

impl std::fmt::Display for Variety {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mut copy = *self;
        let parts: Vec<&str> = VARIETY_PARTS
            .iter()
            .zip(copy.flags_mut())
            .filter_map(|(p, on)| on.then_some(*p))
            .collect();
        match parts.len() {
            0 => f.write_str("none"),
            n if n == VARIETY_PARTS.len() => f.write_str("all"),
            _ => f.write_str(&parts.join(",")),
        }
    }
}

/// Floor, walls and roof.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HallLook {
    /// The floor's mean grey and its tint (linear RGB multipliers).
    pub floor_grey: f32,
    pub floor_tint: [f32; 3],
    /// Spatial frequency of the floor's stains (per metre) and the slab size.
    pub stain_scale: f32,
    pub slab_m: f32,
    /// The tape lines of an old court, their colour and where they run.
    pub tape: Option<[f32; 3]>,
    pub tape_at: (f32, f32),
    /// The block wall's grey and paint; the height of the cladding above it.
    pub wall_grey: f32,
    pub wall_tint: [f32; 3],
    pub block_m: (f32, f32),
    pub cladding_z: f32,
    pub door_every_m: f32,
    pub cladding_grey: f32,
    pub ceiling_grey: f32,
}

impl HallLook {
    /// Renderer version 3's hall.
    pub const NOMINAL: Self = Self {
        floor_grey: 0.62,
        floor_tint: [1.0, 0.98, 0.94],
        stain_scale: 0.35,
        slab_m: 4.0,
        tape: Some([0.55, 0.50, 0.20]),
        tape_at: (6.0, 4.5),
        wall_grey: 0.55,
        wall_tint: [1.0, 1.0, 1.02],
        block_m: (0.4, 0.2),
        cladding_z: 3.2,
        door_every_m: 12.0,
        cladding_grey: 0.32,
        ceiling_grey: 0.45,
    };

    fn draw(rng: &mut impl Rng) -> Self {
        const TAPES: [[f32; 3]; 5] = [
            [0.55, 0.50, 0.20],
            [0.70, 0.70, 0.68],
            [0.50, 0.12, 0.10],
            [0.12, 0.22, 0.50],
            [0.15, 0.40, 0.18],
        ];
        const PAINTS: [[f32; 3]; 5] = [
            [1.0, 1.0, 1.02],
            [1.04, 1.0, 0.88],
            [0.92, 0.98, 1.06],
            [0.94, 1.02, 0.94],
            [1.06, 0.96, 0.92],
        ];
        let tint = |rng: &mut dyn rand::RngCore, spread: f32| -> [f32; 3] {
            std::array::from_fn(|_| 1.0 + rng.random_range(-spread..spread))
        };
        let block_w = rng.random_range(0.3f32..0.6);
        Self {
            floor_grey: rng.random_range(0.30..0.72),
            floor_tint: tint(rng, 0.06),
            stain_scale: rng.random_range(0.15..0.7),
            slab_m: rng.random_range(2.0..6.0),
            tape: rng
                .random_bool(0.7)
                .then(|| TAPES[rng.random_range(0..TAPES.len())]),
            tape_at: (rng.random_range(3.0..9.0), rng.random_range(2.5..6.0)),
            wall_grey: rng.random_range(0.30..0.75),
            wall_tint: PAINTS[rng.random_range(0..PAINTS.len())],
            block_m: (block_w, block_w / 2.0),
            cladding_z: rng.random_range(2.4..4.5),
            door_every_m: rng.random_range(7.0..16.0),
            cladding_grey: rng.random_range(0.2..0.5),
            ceiling_grey: rng.random_range(0.3..0.6),
        }
    }
}

/// The strip lights on one day: where each hangs, which are dead, how each has aged,
/// and each bank's tubes.
#[derive(Debug, Clone, PartialEq)]
pub struct LampLook {
    /// Offset of each lamp from its place on the grid (x, y), metres.
    pub offsets: Vec<(f32, f32)>,
    /// Each lamp's output relative to a new tube (0: dead).
    pub outputs: Vec<f32>,
    /// Each bank's colour temperature in [0, 1] (warm to daylight).
    pub bank_temperatures: [f32; BANKS],
}

impl LampLook {
    fn draw(rng: &mut impl Rng) -> Self {
        Self {
            offsets: (0..LAMPS)
                .map(|_| (rng.random_range(-0.8..0.8), rng.random_range(-0.6..0.6)))
                .collect(),
            outputs: (0..LAMPS)
                .map(|_| {
                    if rng.random_bool(0.07) {
                        0.0
                    } else {
                        rng.random_range(0.75..1.1)
                    }
                })
                .collect(),
            bank_temperatures: std::array::from_fn(|_| rng.random_range(0.0..1.0)),
        }
    }
}

/// The gates' look (a team's gates alike, each worn its own way).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GateLook {
    /// Checks along each corner square's side.
    pub checks: u8,
    pub badge: bool,
    /// Half the width of the white rules along the inner edge (0: none), metres in the
    /// gate's pattern units.
    pub rule: f32,
    pub white: [f32; 3],
    pub black: [f32; 3],
    /// How much scuffing greys the white and lightens the black (0: new).
    pub wear: f32,
    /// The pole's half thickness and colour; the feet's half length.
    pub pole_half: f32,
    pub pole: Option<[f32; 3]>,
    pub foot_half: f32,
}

impl GateLook {
    /// Renderer version 3's gates.
    pub const NOMINAL: Self = Self {
        checks: 4,
        badge: true,
        rule: 0.012,
        white: [0.85; 3],
        black: [0.035, 0.035, 0.04],
        wear: 0.0,
        pole_half: 0.025,
        pole: None,
        foot_half: 0.45,
    };

    fn draw(rng: &mut impl Rng) -> Self {
        const POLES: [[f32; 3]; 4] = [
            [0.05, 0.05, 0.055],
            [0.55, 0.25, 0.06],
            [0.6, 0.6, 0.6],
            [0.15, 0.2, 0.45],
        ];
        Self {
            checks: rng.random_range(3..=5),
            badge: rng.random_bool(0.75),
            rule: if rng.random_bool(0.8) {
                rng.random_range(0.008..0.02)
            } else {
                0.0
            },
            white: {
                let w = rng.random_range(0.65..0.9);
                [w, w, w * rng.random_range(0.95..1.03)]
            },
            black: {
                let b = rng.random_range(0.02..0.07);
                [b, b, b * 1.15]
            },
            wear: rng.random_range(0.0..0.3),
            pole_half: rng.random_range(0.018..0.04),
            pole: rng
                .random_bool(0.6)
                .then(|| POLES[rng.random_range(0..POLES.len())]),
            foot_half: rng.random_range(0.35..0.55),
        }
    }
}

/// A flat print on a wall: two colours in stripes, checks or blocks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Poster {
    /// Wall (0: +y, 1: -y, 2: +x, 3: -x), position along it and height of its centre.
    pub wall: u8,
    pub along: f32,
    pub z: f32,
    pub half: (f32, f32),
    pub colours: [[f32; 3]; 2],
    /// 0: stripes, 1: checks, 2: a band.
    pub pattern: u8,
    pub scale: f32,
}

/// Someone standing outside the cage.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Person {
    pub x: f32,
    pub y: f32,
    pub yaw: f32,
    pub height: f32,
    pub shirt: [f32; 3],
    pub trousers: [f32; 3],
}

/// A spare gate lying flat on the floor outside the cage (not part of the track).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpareGate {
    pub x: f32,
    pub y: f32,
    pub z: f32,
    pub yaw: f32,
}

/// A net hanging between the cage and a wall.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NetPanel {
    /// 0: a plane of constant x, 1: of constant y.
    pub axis: usize,
    pub at: f32,
    pub span: (f32, f32),
    pub top: f32,
    /// Share of light a crossing lets through, and what the thread adds (its cover
    /// times its albedo) times the light falling on it.
    pub transmission: f32,
    pub glow: f32,
}

/// Clutter and distractors.
#[derive(Debug, Clone, PartialEq)]
pub struct Props {
    pub clutter: usize,
    /// Extra clutter colours beside the hall's palette.
    pub palette: Vec<[f32; 3]>,
    pub posters: Vec<Poster>,
    pub people: Vec<Person>,
    pub spare_gates: Vec<SpareGate>,
    pub nets: Vec<NetPanel>,
    /// The cage net's transmission and glow (as [`NetPanel`]'s).
    pub cage_net: (f32, f32),
}

impl Props {
    /// Renderer version 3's: 28 pieces of clutter, the cage net alone.
    pub fn nominal() -> Self {
        Self {
            clutter: 28,
            palette: Vec::new(),
            posters: Vec::new(),
            people: Vec::new(),
            spare_gates: Vec::new(),
            nets: Vec::new(),
            cage_net: (0.85, 0.15 * 0.04),
        }
    }

    fn draw(rng: &mut impl Rng) -> Self {
        let colour = |rng: &mut dyn rand::RngCore| -> [f32; 3] {
            std::array::from_fn(|_| rng.random_range(0.03f32..0.8))
        };
        let palette = (0..rng.random_range(0..5)).map(|_| colour(rng)).collect();
        let posters = (0..rng.random_range(0..7))
            .map(|_| {
                let wall = rng.random_range(0..4u8);
                let half_len = if wall < 2 { HALL_X } else { HALL_Y };
                Poster {
                    wall,
                    along: rng.random_range(-0.85..0.85) * half_len,
                    z: rng.random_range(1.2..3.5),
                    half: (rng.random_range(0.3..1.2), rng.random_range(0.25..0.8)),
                    colours: [colour(rng), colour(rng)],
                    pattern: rng.random_range(0..3),
                    scale: rng.random_range(0.1..0.5),
                }
            })
            .collect();
        let people = (0..rng.random_range(0..5))
            .map(|_| {
                let (x, y) = outside_cage(rng);
                Person {
                    x,
                    y,
                    yaw: rng.random_range(-3.1..3.1),
                    height: rng.random_range(1.55..1.95),
                    shirt: colour(rng),
                    trousers: colour(rng),
                }
            })
            .collect();
        let spare_gates = (0..rng.random_range(0..3))
            .map(|_| {
                let (x, y) = outside_cage(rng);
                SpareGate {
                    x,
                    y,
                    z: 0.02 + 0.04 * rng.random_range(0..3) as f32,
                    yaw: rng.random_range(-3.1..3.1),
                }
            })
            .collect();
        let nets = (0..rng.random_range(0..3))
            .map(|_| {
                let axis = rng.random_range(0..2usize);
                let (lim, wall, span) = if axis == 0 {
                    (CAGE_X, HALL_X, HALL_Y)
                } else {
                    (CAGE_Y, HALL_Y, HALL_X)
                };
                let side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                let a = rng.random_range(-span..span - 2.0);
                let transmission = rng.random_range(0.6..0.9);
                NetPanel {
                    axis,
                    at: side * rng.random_range(lim + 0.5..wall - 0.4),
                    span: (a, a + rng.random_range(2.0..span)),
                    top: rng.random_range(2.5..6.5),
                    transmission,
                    glow: (1.0 - transmission) * rng.random_range(0.02..0.3),
                }
            })
            .collect();
        Self {
            clutter: rng.random_range(14..40),
            palette,
            posters,
            people,
            spare_gates,
            nets,
            cage_net: {
                let transmission = rng.random_range(0.75..0.92);
                (
                    transmission,
                    (1.0 - transmission) * rng.random_range(0.02..0.15),
                )
            },
        }
    }
}

/// A point on the floor between the cage and the walls.
fn outside_cage(rng: &mut (impl Rng + ?Sized)) -> (f32, f32) {
    loop {
        let x = rng.random_range(-HALL_X + 0.6..HALL_X - 0.6);
        let y = rng.random_range(-HALL_Y + 0.6..HALL_Y - 0.6);
        if x.abs() > CAGE_X + 0.5 || y.abs() > CAGE_Y + 0.5 {
            return (x, y);
        }
    }
}

/// Everything the hall looks like on one layout's day.
#[derive(Debug, Clone, PartialEq)]
pub struct Dressing {
    pub hall: HallLook,
    pub lamps: Option<LampLook>,
    pub gates: GateLook,
    pub props: Props,
}

impl Dressing {
    /// Renderer version 3's hall.
    pub fn nominal() -> Self {
        Self {
            hall: HallLook::NOMINAL,
            lamps: None,
            gates: GateLook::NOMINAL,
            props: Props::nominal(),
        }
    }

    /// The parts of `variety` drawn from `rng`, the rest nominal. Every part is drawn
    /// whether on or not, so that one part's switch leaves the others' draws alone.
    pub fn draw(rng: &mut impl Rng, variety: &Variety) -> Self {
        let hall = HallLook::draw(rng);
        let lamp_look = LampLook::draw(rng);
        let gates = GateLook::draw(rng);
        let props = Props::draw(rng);
        Self {
            hall: if variety.hall {
                hall
            } else {
                HallLook::NOMINAL
            },
            lamps: variety.lamps.then_some(lamp_look),
            gates: if variety.gates {
                gates
            } else {
                GateLook::NOMINAL
            },
            props: if variety.distractors {
                props
            } else {
                Props::nominal()
            },
        }
    }
}

/// A camera unit's sensor around `base`: sensitivity 0.75 to 1.3 times, read noise 0.6
/// to 1.8 times, row noise 0.3 to 1.5 times, hot pixels 0.33 to 3.3 times, gamma within
/// 0.3 (a noise that `base` switches off stays off).
pub fn draw_sensor(rng: &mut impl Rng, base: &SensorModel) -> SensorModel {
    SensorModel {
        electrons_per_unit_s: base.electrons_per_unit_s * rng.random_range(0.75..1.3),
        read_noise: base.read_noise * rng.random_range(0.6..1.8),
        row_noise: base.row_noise * rng.random_range(0.3..1.5),
        hot_pixel_share: (base.hot_pixel_share * rng.random_range(0.33..3.3)).min(1.0),
        gamma: base.gamma + rng.random_range(-0.3..0.3),
        ..*base
    }
}

/// A recording's calibration around the lab's: focal length within 3 %, principal
/// point within 1.5 % of the image, each distortion coefficient within 10 %; the mount
/// pitched within 4 degrees of the lab's 18, rolled and yawed within 1.5, moved within
/// 1 cm.
pub fn draw_calibration(
    rng: &mut impl Rng,
    camera: &KannalaBrandt,
    extrinsics: &Extrinsics,
) -> (KannalaBrandt, Extrinsics) {
    let f = rng.random_range(0.97..1.03);
    let aspect = rng.random_range(0.995..1.005);
    let (w, h) = (camera.width as f64, camera.height as f64);
    let mut k = camera.k;
    for c in &mut k {
        *c *= rng.random_range(0.9..1.1);
    }
    let intrinsics = KannalaBrandt {
        fx: camera.fx * f,
        fy: camera.fy * f * aspect,
        cx: camera.cx + w * rng.random_range(-0.015..0.015),
        cy: camera.cy + h * rng.random_range(-0.015..0.015),
        k,
        ..*camera
    };
    let deg = |d: f64| d.to_radians();
    let tilt = UnitQuaternion::from_euler_angles(
        rng.random_range(-deg(1.5)..deg(1.5)),
        rng.random_range(-deg(4.0)..deg(4.0)),
        rng.random_range(-deg(1.5)..deg(1.5)),
    );
    let shift = Vector3::from_fn(|_, _| rng.random_range(-0.01..0.01));
    let mount = Extrinsics {
        // Body-frame axes: pitch about y, roll about x, yaw about z, applied to the
        // camera-to-body rotation.
        rotation: tilt * extrinsics.rotation,
        translation: extrinsics.translation + shift,
    };
    (intrinsics, mount)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn parts_parse_and_print() {
        assert_eq!(Variety::parse("all").unwrap(), Variety::ALL);
        assert_eq!(Variety::parse("none").unwrap(), Variety::NONE);
        let v = Variety::parse("hall, gates").unwrap();
        assert!(v.hall && v.gates && !v.lamps && !v.camera);
        assert_eq!(v.to_string(), "hall,gates");
        assert_eq!(Variety::parse(&v.to_string()).unwrap(), v);
        let e = Variety::parse("hall,glitter").unwrap_err();
        assert!(e.contains("glitter"), "{e}");
    }

    #[test]
    fn one_part_switched_leaves_the_others_draws() {
        let draw = |v: &Variety| Dressing::draw(&mut ChaCha8Rng::seed_from_u64(3), v);
        let all = draw(&Variety::ALL);
        let no_hall = draw(&Variety {
            hall: false,
            ..Variety::ALL
        });
        assert_eq!(no_hall.hall, HallLook::NOMINAL);
        assert_eq!(no_hall.gates, all.gates);
        assert_eq!(no_hall.props, all.props);
        assert_eq!(no_hall.lamps, all.lamps);
        assert_eq!(draw(&Variety::NONE), Dressing::nominal());
    }

    #[test]
    fn draws_differ_between_seeds_and_repeat_for_one() {
        let d = |s| Dressing::draw(&mut ChaCha8Rng::seed_from_u64(s), &Variety::ALL);
        assert_eq!(d(5), d(5));
        assert_ne!(d(5), d(6));
        let lamps = d(5).lamps.unwrap();
        assert_eq!(lamps.offsets.len(), LAMPS);
        assert!(lamps.outputs.iter().all(|o| (0.0..=1.1).contains(o)));
    }

    #[test]
    fn calibration_stays_near_the_lab_and_its_rotation_stays_a_rotation() {
        let cam = KannalaBrandt::LAB_1440X1080.scaled(320, 240);
        let ext = Extrinsics::lab_default();
        for s in 0..20 {
            let (c, e) = draw_calibration(&mut ChaCha8Rng::seed_from_u64(s), &cam, &ext);
            assert!((c.fx / cam.fx - 1.0).abs() <= 0.031);
            assert!((c.cx - cam.cx).abs() <= 0.015 * 320.0 + 1e-9);
            assert!((e.translation - ext.translation).norm() < 0.018);
            let angle = e.rotation.angle_to(&ext.rotation).to_degrees();
            assert!(angle < 4.6, "{angle}");
        }
    }
}
