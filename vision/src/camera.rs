//! The Kannala–Brandt fisheye model as OpenCV's `cv::fisheye` defines it (docs/DATA.md,
//! "Conventions"),
//! its calibration files, and the camera-to-body extrinsics.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Point2, Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Newton's method stops when a step is below this (radians).
pub const UNPROJECT_TOLERANCE_RAD: f64 = 1e-10;
const UNPROJECT_MAX_ITERATIONS: usize = 50;

/// Intrinsics of a Kannala–Brandt (equidistant) fisheye camera.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KannalaBrandt {
    /// Always `"kannala-brandt"`; kept so that a file says what it is.
    #[serde(default = "model_name")]
    pub model: ModelName,
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// k1..k4 of `theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)`.
    pub k: [f64; 4],
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum ModelName {
    #[default]
    KannalaBrandt,
}

fn model_name() -> ModelName {
    ModelName::KannalaBrandt
}

#[derive(Debug, Error, PartialEq)]
pub enum UnprojectError {
    #[error("pixel ({u}, {v}) lies beyond the fisheye's monotonic range")]
    OutOfRange { u: f64, v: f64 },
    #[error("Newton's method did not converge for pixel ({u}, {v})")]
    NoConvergence { u: f64, v: f64 },
}

impl KannalaBrandt {
    /// The lab's calibration of its 1440x1080, 140° fisheye (docs/DATA.md, "Conventions").
    pub const LAB_1440X1080: KannalaBrandt = KannalaBrandt {
        model: ModelName::KannalaBrandt,
        width: 1440,
        height: 1080,
        fx: 636.6533,
        fy: 636.8863,
        cx: 718.9655,
        cy: 538.6638,
        k: [0.0082426, -0.0038525, 0.0045159, -0.0014883],
    };

    /// The lab calibration scaled to the model input, 160x120 (divide by 9).
    pub fn lab_160x120() -> Self {
        Self::LAB_1440X1080.scaled(160, 120)
    }

    /// Whether frames of `width`x`height` are this calibration's image at another scale:
    /// the same aspect ratio within 1 % (what [`KannalaBrandt::scaled`] can describe).
    pub fn fits(&self, width: u32, height: u32) -> bool {
        let aspect = |w: u32, h: u32| w as f64 / h.max(1) as f64;
        (aspect(self.width, self.height) / aspect(width, height) - 1.0).abs() <= 0.01
    }

    /// The same lens at another resolution: focal lengths and principal point scale with
    /// the image, the distortion does not (the authors divide by 9 for 160x120).
    pub fn scaled(&self, width: u32, height: u32) -> Self {
        let sx = width as f64 / self.width as f64;
        let sy = height as f64 / self.height as f64;
        Self {
            width,
            height,
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: self.cx * sx,
            cy: self.cy * sy,
            ..*self
        }
    }

    #[inline(always)]
    fn distort(&self, theta: f64) -> f64 {
        let t2 = theta * theta;
        let [k1, k2, k3, k4] = self.k;
        theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
    }

    fn distort_derivative(&self, theta: f64) -> f64 {
        let t2 = theta * theta;
        let [k1, k2, k3, k4] = self.k;
        1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + t2 * 9.0 * k4)))
    }

    /// Projects a point in the optical frame (x right, y down, z forward) to pixels.
    /// `None` for points on or behind the image plane (z <= 0).
    pub fn project(&self, p: &Vector3<f64>) -> Option<Point2<f64>> {
        if p.z <= 0.0 {
            return None;
        }
        let (a, b) = (p.x / p.z, p.y / p.z);
        let r = (a * a + b * b).sqrt();
        let theta = r.atan();
        // theta_d / r -> 1 as r -> 0.
        let scale = if r < 1e-12 {
            1.0
        } else {
            self.distort(theta) / r
        };
        Some(Point2::new(
            self.fx * scale * a + self.cx,
            self.fy * scale * b + self.cy,
        ))
    }

    /// [`KannalaBrandt::project`] of many points at once, `(x[i], y[i], z[i])` to
    /// `(u[i], v[i])`, NaN for a point on or behind the image plane (which
    /// [`KannalaBrandt::contains`] and any comparison then reject). The same arithmetic as
    /// `project` in the same order, but with [`atan_nonnegative`] for libm's `atan`, so
    /// that the loop vectorises: pixels agree with `project`'s within 1e-9 of a pixel
    /// (tested). The gate fit projects some ten thousand points a detection.
    ///
    /// # Panics
    /// If the five slices differ in length.
    pub fn project_many(&self, x: &[f64], y: &[f64], z: &[f64], u: &mut [f64], v: &mut [f64]) {
        let n = x.len();
        assert!(
            y.len() == n && z.len() == n && u.len() == n && v.len() == n,
            "project_many: slices of different lengths"
        );
        project_many_kernel(self, x, y, z, u, v);
    }

    /// The unit ray through a pixel, inverting `theta_d(theta)` by Newton's method.
    pub fn unproject(&self, px: &Point2<f64>) -> Result<Vector3<f64>, UnprojectError> {
        let mx = (px.x - self.cx) / self.fx;
        let my = (px.y - self.cy) / self.fy;
        let theta_d = (mx * mx + my * my).sqrt();
        if theta_d < 1e-15 {
            return Ok(Vector3::z());
        }
        let err = |e: fn(f64, f64) -> UnprojectError| e(px.x, px.y);
        let mut theta = theta_d.min(std::f64::consts::FRAC_PI_2);
        for _ in 0..UNPROJECT_MAX_ITERATIONS {
            let slope = self.distort_derivative(theta);
            if slope <= 0.0 {
                return Err(err(|u, v| UnprojectError::OutOfRange { u, v }));
            }
            let step = (self.distort(theta) - theta_d) / slope;
            theta -= step;
            if !(0.0..std::f64::consts::PI).contains(&theta) {
                return Err(err(|u, v| UnprojectError::OutOfRange { u, v }));
            }
            if step.abs() < UNPROJECT_TOLERANCE_RAD {
                let s = theta.sin() / theta_d;
                return Ok(Vector3::new(mx * s, my * s, theta.cos()));
            }
        }
        Err(err(|u, v| UnprojectError::NoConvergence { u, v }))
    }

    /// Whether a pixel lies inside the image (`0 <= u < width`, `0 <= v < height`).
    pub fn contains(&self, px: &Point2<f64>) -> bool {
        px.x >= 0.0 && px.y >= 0.0 && px.x < self.width as f64 && px.y < self.height as f64
    }

    /// From OpenCV's `K` (3x3, row-major) and `D` (k1..k4) of `cv::fisheye::calibrate`.
    pub fn from_opencv(
        k: &[f64; 9],
        d: &[f64; 4],
        width: u32,
        height: u32,
    ) -> Result<Self, CalibrationError> {
        if k[1] != 0.0 {
            return Err(CalibrationError::Invalid {
                path: None,
                key: "K".into(),
                reason: "skewed camera matrices (K[0][1] != 0) are not supported".into(),
            });
        }
        let cam = Self {
            model: ModelName::KannalaBrandt,
            width,
            height,
            fx: k[0],
            fy: k[4],
            cx: k[2],
            cy: k[5],
            k: *d,
        };
        cam.validate(None)?;
        Ok(cam)
    }

    /// Checks the values make a usable camera.
    pub fn validate(&self, path: Option<&Path>) -> Result<(), CalibrationError> {
        let bad = |key: &str, reason: &str| CalibrationError::Invalid {
            path: path.map(Path::to_path_buf),
            key: key.into(),
            reason: reason.into(),
        };
        if self.width == 0 || self.height == 0 {
            return Err(bad("width/height", "image size must be positive"));
        }
        for (key, v) in [("fx", self.fx), ("fy", self.fy)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(key, "focal length must be finite and positive"));
            }
        }
        for (key, v) in [("cx", self.cx), ("cy", self.cy)] {
            if !v.is_finite() {
                return Err(bad(key, "principal point must be finite"));
            }
        }
        if self.k.iter().any(|v| !v.is_finite()) {
            return Err(bad("k", "distortion coefficients must be finite"));
        }
        Ok(())
    }
}

/// Camera-to-body transform: `p_body = R_bc * p_cam + t_bc` (docs/DATA.md, "Conventions").
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Extrinsics {
    pub rotation: UnitQuaternion<f64>,
    pub translation: Vector3<f64>,
}

/// On-disk form of [`Extrinsics`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExtrinsicsFile {
    /// Hamilton quaternion (w, x, y, z) of the camera-to-body rotation R_bc.
    pub rotation_wxyz: [f64; 4],
    /// Camera centre in the body frame, metres.
    pub translation: [f64; 3],
}

impl Extrinsics {
    /// The lab drone's camera: pitched up by 18°, at (0.05, 0, 0.01) m.
    pub fn lab_default() -> Self {
        Self::pitched_up(18f64.to_radians(), Vector3::new(0.05, 0.0, 0.01))
    }

    /// A forward-looking optical frame tilted up by `pitch_up` radians.
    pub fn pitched_up(pitch_up: f64, translation: Vector3<f64>) -> Self {
        // Columns: where the optical x (right), y (down) and z (forward) axes point in the
        // body frame (x forward, y left, z up).
        let optical_to_body = Rotation3::from_matrix_unchecked(Matrix3::new(
            0.0, 0.0, 1.0, //
            -1.0, 0.0, 0.0, //
            0.0, -1.0, 0.0,
        ));
        // A rotation about body y by -pitch lifts the x axis towards +z.
        let tilt = Rotation3::from_axis_angle(&Vector3::y_axis(), -pitch_up);
        Self {
            rotation: UnitQuaternion::from_rotation_matrix(&(tilt * optical_to_body)),
            translation,
        }
    }

    pub fn to_file(&self) -> ExtrinsicsFile {
        let q = self.rotation.quaternion();
        ExtrinsicsFile {
            rotation_wxyz: [q.w, q.i, q.j, q.k],
            translation: self.translation.into(),
        }
    }

    pub fn from_file(f: &ExtrinsicsFile, path: Option<&Path>) -> Result<Self, CalibrationError> {
        let [w, x, y, z] = f.rotation_wxyz;
        let q = nalgebra::Quaternion::new(w, x, y, z);
        let norm = q.norm();
        if !norm.is_finite() || (norm - 1.0).abs() > 1e-6 {
            return Err(CalibrationError::Invalid {
                path: path.map(Path::to_path_buf),
                key: "extrinsics.rotation_wxyz".into(),
                reason: format!("not a unit quaternion (norm {norm})"),
            });
        }
        if f.translation.iter().any(|v| !v.is_finite()) {
            return Err(CalibrationError::Invalid {
                path: path.map(Path::to_path_buf),
                key: "extrinsics.translation".into(),
                reason: "must be finite".into(),
            });
        }
        Ok(Self {
            rotation: UnitQuaternion::new_unchecked(q),
            translation: Vector3::from(f.translation),
        })
    }
}

impl Default for Extrinsics {
    fn default() -> Self {
        Self::lab_default()
    }
}

#[derive(Debug, Error)]
pub enum CalibrationError {
    #[error("reading {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("{}key `{key}`: {reason}", path.as_ref().map(|p| format!("{}: ", p.display())).unwrap_or_default())]
    Invalid {
        path: Option<PathBuf>,
        key: String,
        reason: String,
    },
    #[error("{}: no [extrinsics] (camera-to-body) in it; name a file that has them", .0.display())]
    NoExtrinsics(PathBuf),
}

/// A calibration file: `[camera]` and optionally `[extrinsics]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationFile {
    pub camera: KannalaBrandt,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub extrinsics: Option<ExtrinsicsFile>,
}

/// A loaded calibration: intrinsics and, when the file had them, extrinsics.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    pub camera: KannalaBrandt,
    pub extrinsics: Option<Extrinsics>,
}

impl Calibration {
    /// The camera model of `path` and the camera-to-body extrinsics of `extrinsics` (a
    /// calibration file's `[extrinsics]`) or, without it, of `path` itself.
    pub fn load_with_extrinsics(
        path: &Path,
        extrinsics: Option<&Path>,
    ) -> Result<(KannalaBrandt, Extrinsics), CalibrationError> {
        let cal = Self::load(path)?;
        let from = extrinsics.unwrap_or(path);
        let e = match extrinsics {
            Some(e) => Self::load(e)?.extrinsics,
            None => cal.extrinsics,
        };
        Ok((
            cal.camera,
            e.ok_or_else(|| CalibrationError::NoExtrinsics(from.to_path_buf()))?,
        ))
    }

    /// Loads gatelight TOML, a Kalibr camchain (`pinhole-equi`) or OpenCV `K`/`D` YAML,
    /// told apart by extension and content.
    pub fn load(path: &Path) -> Result<Self, CalibrationError> {
        let text = std::fs::read_to_string(path).map_err(|source| CalibrationError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
        match ext {
            "toml" => Self::from_toml(&text, path),
            "yaml" | "yml" | "json" => {
                if text.contains("camera_model") {
                    Self::from_kalibr(&text, path)
                } else {
                    Self::from_opencv_yaml(&text, path)
                }
            }
            _ => Err(CalibrationError::Parse {
                path: path.to_path_buf(),
                message: format!(
                    "unknown calibration format `.{ext}`: expected .toml (gatelight), \
                     .yaml (Kalibr camchain or OpenCV K/D) or .json (OpenCV K/D)"
                ),
            }),
        }
    }

    pub fn from_toml(text: &str, path: &Path) -> Result<Self, CalibrationError> {
        let file: CalibrationFile = toml::from_str(text).map_err(|e| CalibrationError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        file.camera.validate(Some(path))?;
        let extrinsics = file
            .extrinsics
            .as_ref()
            .map(|e| Extrinsics::from_file(e, Some(path)))
            .transpose()?;
        Ok(Self {
            camera: file.camera,
            extrinsics,
        })
    }

    pub fn to_toml(&self) -> String {
        let file = CalibrationFile {
            camera: self.camera,
            extrinsics: self.extrinsics.map(|e| e.to_file()),
        };
        // Serialising plain numbers and arrays cannot fail.
        toml::to_string(&file).unwrap_or_default()
    }

    /// Kalibr camchain YAML: the first camera (`cam0`) with `camera_model: pinhole` and
    /// `distortion_model: equidistant`. `T_cam_imu`, when present, gives the extrinsics
    /// (the IMU frame taken as the body frame).
    pub fn from_kalibr(text: &str, path: &Path) -> Result<Self, CalibrationError> {
        let parse_err = |message: String| CalibrationError::Parse {
            path: path.to_path_buf(),
            message,
        };
        let invalid = |key: &str, reason: String| CalibrationError::Invalid {
            path: Some(path.to_path_buf()),
            key: key.into(),
            reason,
        };
        let doc: serde_yaml::Value =
            serde_yaml::from_str(text).map_err(|e| parse_err(e.to_string()))?;
        let cam = doc
            .get("cam0")
            .ok_or_else(|| invalid("cam0", "no camera `cam0` in the camchain".into()))?;
        let field = |key: &str| {
            cam.get(key)
                .ok_or_else(|| invalid(&format!("cam0.{key}"), "missing".into()))
        };
        let model = field("camera_model")?.as_str().unwrap_or("");
        let dist = field("distortion_model")?.as_str().unwrap_or("");
        if model != "pinhole" || dist != "equidistant" {
            return Err(invalid(
                "cam0.camera_model",
                format!("`{model}-{dist}` is not the Kannala-Brandt model (pinhole-equi)"),
            ));
        }
        let numbers = |key: &str, n: usize| -> Result<Vec<f64>, CalibrationError> {
            let v = field(key)?
                .as_sequence()
                .ok_or_else(|| invalid(&format!("cam0.{key}"), "not a list".into()))?;
            let out: Option<Vec<f64>> = v.iter().map(serde_yaml::Value::as_f64).collect();
            match out {
                Some(out) if out.len() == n => Ok(out),
                _ => Err(invalid(
                    &format!("cam0.{key}"),
                    format!("expected {n} numbers"),
                )),
            }
        };
        let intr = numbers("intrinsics", 4)?;
        let d = numbers("distortion_coeffs", 4)?;
        let res = numbers("resolution", 2)?;
        let camera = KannalaBrandt {
            model: ModelName::KannalaBrandt,
            width: res[0] as u32,
            height: res[1] as u32,
            fx: intr[0],
            fy: intr[1],
            cx: intr[2],
            cy: intr[3],
            k: [d[0], d[1], d[2], d[3]],
        };
        camera.validate(Some(path))?;
        let extrinsics = match cam.get("T_cam_imu") {
            None => None,
            Some(t) => Some(kalibr_extrinsics(t).map_err(|r| invalid("cam0.T_cam_imu", r))?),
        };
        Ok(Self { camera, extrinsics })
    }

    /// OpenCV `FileStorage` YAML or JSON with `K` (3x3) and `D` (4), plus the image size as
    /// `image_width`/`image_height` (or `width`/`height`).
    pub fn from_opencv_yaml(text: &str, path: &Path) -> Result<Self, CalibrationError> {
        let invalid = |key: &str, reason: String| CalibrationError::Invalid {
            path: Some(path.to_path_buf()),
            key: key.into(),
            reason,
        };
        // FileStorage writes a YAML 1.0 directive that YAML 1.2 parsers reject.
        let body: String = text
            .lines()
            .filter(|l| !l.starts_with("%YAML"))
            .collect::<Vec<_>>()
            .join("\n");
        let doc: serde_yaml::Value =
            serde_yaml::from_str(&body).map_err(|e| CalibrationError::Parse {
                path: path.to_path_buf(),
                message: e.to_string(),
            })?;
        let k = opencv_matrix(&doc, "K").map_err(|r| invalid("K", r))?;
        let d = opencv_matrix(&doc, "D").map_err(|r| invalid("D", r))?;
        let k: [f64; 9] = k
            .try_into()
            .map_err(|_| invalid("K", "expected 9 numbers (3x3)".into()))?;
        let d: [f64; 4] = d
            .try_into()
            .map_err(|_| invalid("D", "expected 4 numbers (k1..k4)".into()))?;
        let size = |keys: [&str; 2]| {
            keys.iter()
                .find_map(|k| doc.get(*k).and_then(serde_yaml::Value::as_u64))
                .ok_or_else(|| invalid(keys[0], format!("missing (or `{}`)", keys[1])))
        };
        let width = size(["image_width", "width"])? as u32;
        let height = size(["image_height", "height"])? as u32;
        let camera = KannalaBrandt::from_opencv(&k, &d, width, height).map_err(|e| match e {
            CalibrationError::Invalid { key, reason, .. } => invalid(&key, reason),
            other => other,
        })?;
        Ok(Self {
            camera,
            extrinsics: None,
        })
    }
}

/// Numbers of an OpenCV matrix: `!!opencv-matrix {rows, cols, dt, data}` or a plain
/// (possibly nested) list.
fn opencv_matrix(doc: &serde_yaml::Value, key: &str) -> Result<Vec<f64>, String> {
    let mut v = doc.get(key).ok_or("missing")?;
    if let serde_yaml::Value::Tagged(t) = v {
        v = &t.value;
    }
    if let Some(data) = v.get("data") {
        v = data;
    }
    let mut out = Vec::new();
    flatten_numbers(v, &mut out)?;
    Ok(out)
}

fn flatten_numbers(v: &serde_yaml::Value, out: &mut Vec<f64>) -> Result<(), String> {
    match v {
        serde_yaml::Value::Sequence(items) => {
            for item in items {
                flatten_numbers(item, out)?;
            }
            Ok(())
        }
        other => {
            out.push(other.as_f64().ok_or("not a number")?);
            Ok(())
        }
    }
}

fn kalibr_extrinsics(t: &serde_yaml::Value) -> Result<Extrinsics, String> {
    let mut m = Vec::new();
    flatten_numbers(t, &mut m)?;
    if m.len() != 16 {
        return Err("expected a 4x4 matrix".into());
    }
    // T_cam_imu maps body (IMU) points into the camera frame; invert it.
    let r_cb = Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
    let t_cb = Vector3::new(m[3], m[7], m[11]);
    let r_bc = r_cb.transpose();
    let rot = Rotation3::from_matrix(&r_bc);
    if (rot.matrix() - r_bc).abs().max() > 1e-6 {
        return Err("rotation part is not orthonormal".into());
    }
    Ok(Extrinsics {
        rotation: UnitQuaternion::from_rotation_matrix(&rot),
        translation: -(r_bc * t_cb),
    })
}

crate::simd_kernel! {
    fn project_many_kernel(
        camera: &KannalaBrandt,
        x: &[f64],
        y: &[f64],
        z: &[f64],
        u: &mut [f64],
        v: &mut [f64],
    ) {
        let KannalaBrandt { fx, fy, cx, cy, .. } = *camera;
        for ((((u, v), &x), &y), &z) in u.iter_mut().zip(v.iter_mut()).zip(x).zip(y).zip(z) {
            let (a, b) = (x / z, y / z);
            let r = (a * a + b * b).sqrt();
            let distorted = camera.distort(atan_nonnegative(r));
            let scale = if r < 1e-12 { 1.0 } else { distorted / r };
            let front = z > 0.0;
            *u = if front { fx * scale * a + cx } else { f64::NAN };
            *v = if front { fy * scale * b + cy } else { f64::NAN };
        }
    }
}

/// `atan(x)` for `x >= 0` (NaN stays NaN), within two units in the last place of libm's,
/// written without branches or calls so that a loop over it vectorises (libm's `atan`
/// is a call per value, and no well-kept crate offers one that compiles for the vector
/// unit chosen at run time). The method is Cephes' `atan` (S. L. Moshier, Cephes Math
/// Library 2.8, 2000; docs/MAP.md, "The gate's size as a range cue"): the argument
/// reduced to `|t| <= 0.66` by `atan(x) = pi/2 + atan(-1/x)` above `tan(3 pi/8)` and
/// `pi/4 + atan((x-1)/(x+1))` above 0.66, then `t + t^3 P(t^2)/Q(t^2)` with its
/// degree-4/5 rational coefficients.
#[inline(always)]
pub fn atan_nonnegative(x: f64) -> f64 {
    const TAN_3PI_8: f64 = 2.414_213_562_373_095;
    // The part of pi/2 that a double drops (half of it for pi/4).
    const MORE_BITS: f64 = 6.123_233_995_736_766e-17;
    const P: [f64; 5] = [
        -8.750_608_600_031_904e-1,
        -1.615_753_718_733_365e1,
        -7.500_855_792_314_705e1,
        -1.228_866_684_490_136_2e2,
        -6.485_021_904_942_025e1,
    ];
    const Q: [f64; 5] = [
        2.485_846_490_142_306_3e1,
        1.650_270_098_316_988_6e2,
        4.328_810_604_912_903e2,
        4.853_903_996_359_137e2,
        1.945_506_571_482_614e2,
    ];
    let far = x > TAN_3PI_8;
    let middle = !far && x > 0.66;
    // Both reductions are computed and one kept: selects, not branches.
    let reduced_far = -1.0 / x;
    let reduced_middle = (x - 1.0) / (x + 1.0);
    let t = if far {
        reduced_far
    } else if middle {
        reduced_middle
    } else {
        x
    };
    let base = if far {
        std::f64::consts::FRAC_PI_2
    } else if middle {
        std::f64::consts::FRAC_PI_4
    } else {
        0.0
    };
    let extra = if far {
        MORE_BITS
    } else if middle {
        0.5 * MORE_BITS
    } else {
        0.0
    };
    let z = t * t;
    let p = (((P[0] * z + P[1]) * z + P[2]) * z + P[3]) * z + P[4];
    let q = ((((z + Q[0]) * z + Q[1]) * z + Q[2]) * z + Q[3]) * z + Q[4];
    base + (t * (z * p / q) + t + extra)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lab() -> KannalaBrandt {
        KannalaBrandt::LAB_1440X1080
    }

    /// Distance in units in the last place between two finite doubles of one sign.
    fn ulps(a: f64, b: f64) -> u64 {
        (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs()
    }

    #[test]
    fn the_vectorisable_atan_is_libms_within_two_ulps() {
        let mut worst = 0;
        // Every range of the reduction, densely: 1e-12 to 1e6; then its edges.
        for i in 0..=200_000 {
            let x = 10f64.powf(-12.0 + 18.0 * i as f64 / 200_000.0);
            worst = worst.max(ulps(atan_nonnegative(x), x.atan()));
        }
        for x in [
            0.0,
            0.66,
            0.660_000_000_000_000_1,
            2.414_213_562_373_095,
            1.0,
            1e300,
        ] {
            worst = worst.max(ulps(atan_nonnegative(x), x.atan()));
        }
        assert!(worst <= 2, "{worst} ulps");
        assert_eq!(atan_nonnegative(f64::INFINITY), std::f64::consts::FRAC_PI_2);
        assert!(atan_nonnegative(f64::NAN).is_nan());
    }

    #[test]
    fn projecting_many_points_is_projecting_each() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let camera = KannalaBrandt::lab_160x120();
        // Odd length, so that every vector width leaves a remainder; some points behind.
        let n = 1001;
        let (mut x, mut y, mut z) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        for i in 0..n {
            x[i] = rng.random_range(-20.0..20.0);
            y[i] = rng.random_range(-20.0..20.0);
            z[i] = rng.random_range(-2.0..20.0);
        }
        // The principal axis, where the scale is 1.
        (x[0], y[0], z[0]) = (0.0, 0.0, 3.0);
        let (mut u, mut v) = (vec![0.0; n], vec![0.0; n]);
        camera.project_many(&x, &y, &z, &mut u, &mut v);
        for i in 0..n {
            match camera.project(&Vector3::new(x[i], y[i], z[i])) {
                Some(px) => assert!(
                    (px.x - u[i]).abs() < 1e-9 && (px.y - v[i]).abs() < 1e-9,
                    "point {i}: ({}, {}) against ({}, {})",
                    u[i],
                    v[i],
                    px.x,
                    px.y
                ),
                None => assert!(u[i].is_nan() && v[i].is_nan(), "point {i} behind"),
            }
        }
    }

    #[test]
    fn principal_axis_projects_to_principal_point() {
        let px = lab().project(&Vector3::new(0.0, 0.0, 2.0)).unwrap();
        assert!((px.x - 718.9655).abs() < 1e-12 && (px.y - 538.6638).abs() < 1e-12);
    }

    #[test]
    fn known_value_matches_hand_computation() {
        // a = 0.5, b = 0.25: r = 0.5590170, theta = atan(r) = 0.5097396.
        let c = lab();
        let theta: f64 = 0.5590169943749474f64.atan();
        let t2 = theta * theta;
        let td = theta
            * (1.0 + 0.0082426 * t2 - 0.0038525 * t2 * t2 + 0.0045159 * t2.powi(3)
                - 0.0014883 * t2.powi(4));
        let s = td / 0.5590169943749474;
        let px = c.project(&Vector3::new(1.0, 0.5, 2.0)).unwrap();
        assert!((px.x - (636.6533 * s * 0.5 + 718.9655)).abs() < 1e-9);
        assert!((px.y - (636.8863 * s * 0.25 + 538.6638)).abs() < 1e-9);
        // theta = 0.5097396 rad, theta_d differs from theta by ~0.4 %.
        assert!((theta - 0.509_739_6).abs() < 1e-6);
        assert!((td / theta - 1.0).abs() < 0.005);
    }

    #[test]
    fn behind_the_camera_does_not_project() {
        assert!(lab().project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
        assert!(lab().project(&Vector3::new(1.0, 0.0, 0.0)).is_none());
    }

    #[test]
    fn round_trip_over_the_whole_image() {
        for cam in [lab(), KannalaBrandt::lab_160x120()] {
            let mut worst: f64 = 0.0;
            // Every pixel, off its centre, up to the image's far corners.
            for v in 0..cam.height {
                for u in 0..cam.width {
                    let px = Point2::new(u as f64 + 0.25, v as f64 + 0.75);
                    let ray = cam.unproject(&px).unwrap();
                    assert!((ray.norm() - 1.0).abs() < 1e-12);
                    let back = cam.project(&(ray * 3.7)).unwrap();
                    worst = worst.max((back - px).norm());
                }
            }
            assert!(worst < 1e-6, "worst round-trip error {worst} px");
        }
    }

    #[test]
    fn field_of_view_is_about_140_degrees() {
        let c = lab();
        let left = c.unproject(&Point2::new(0.0, c.cy)).unwrap();
        let right = c.unproject(&Point2::new(c.width as f64, c.cy)).unwrap();
        let fov = left.angle(&right).to_degrees();
        assert!((125.0..150.0).contains(&fov), "horizontal fov {fov}");
    }

    #[test]
    fn a_calibration_fits_frames_of_its_shape_only() {
        let c = KannalaBrandt::LAB_1440X1080;
        assert!(c.fits(1440, 1080) && c.fits(160, 120) && c.fits(1280, 960));
        assert!(!c.fits(1280, 800) && !c.fits(1440, 800));
    }

    #[test]
    fn extrinsics_missing_from_both_files_name_the_file() {
        let dir = std::env::temp_dir().join(format!("gl-cal-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let bare = dir.join("bare.toml");
        let cal = Calibration {
            camera: KannalaBrandt::LAB_1440X1080,
            extrinsics: None,
        };
        std::fs::write(&bare, cal.to_toml()).unwrap();
        let e = Calibration::load_with_extrinsics(&bare, None).unwrap_err();
        assert!(
            matches!(&e, CalibrationError::NoExtrinsics(p) if p == &bare),
            "{e}"
        );
        let full = dir.join("full.toml");
        let with = Calibration {
            extrinsics: Some(Extrinsics::lab_default()),
            ..cal
        };
        std::fs::write(&full, with.to_toml()).unwrap();
        let (camera, e) = Calibration::load_with_extrinsics(&bare, Some(&full)).unwrap();
        assert_eq!(camera, KannalaBrandt::LAB_1440X1080);
        assert!(e.rotation.angle_to(&Extrinsics::lab_default().rotation) < 1e-9);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn scaling_divides_by_nine() {
        let s = KannalaBrandt::lab_160x120();
        assert!((s.fx - 636.6533 / 9.0).abs() < 1e-12);
        assert!((s.cy - 538.6638 / 9.0).abs() < 1e-12);
        assert_eq!((s.width, s.height), (160, 120));
        // A ray lands at the same relative position at both sizes.
        let p = Vector3::new(0.3, -0.2, 1.0);
        let big = lab().project(&p).unwrap();
        let small = s.project(&p).unwrap();
        assert!((big.x / 9.0 - small.x).abs() < 1e-9);
    }

    #[test]
    fn extrinsics_point_the_optical_axis_up_18_degrees() {
        let e = Extrinsics::lab_default();
        let axis = e.rotation * Vector3::z();
        let expect = Vector3::new(18f64.to_radians().cos(), 0.0, 18f64.to_radians().sin());
        assert!((axis - expect).norm() < 1e-12);
        // optical x (right) is body -y; optical y (down) has no y component.
        assert!((e.rotation * Vector3::x() - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12);
        assert!((e.rotation * Vector3::y()).y.abs() < 1e-12);
    }

    #[test]
    fn toml_round_trip_and_unknown_keys() {
        let cal = Calibration {
            camera: lab(),
            extrinsics: Some(Extrinsics::lab_default()),
        };
        let text = cal.to_toml();
        let back = Calibration::from_toml(&text, Path::new("cam.toml")).unwrap();
        assert_eq!(back.camera, cal.camera);
        let e = back.extrinsics.unwrap();
        assert!(e.rotation.angle_to(&cal.extrinsics.unwrap().rotation) < 1e-12);

        let bad = text.replace("fx =", "focal =");
        let err = Calibration::from_toml(&bad, Path::new("cam.toml")).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("cam.toml") && msg.contains("focal"), "{msg}");
    }

    #[test]
    fn negative_focal_length_is_rejected_by_key() {
        let mut c = lab();
        c.fy = -1.0;
        let err = c
            .validate(Some(Path::new("x.toml")))
            .unwrap_err()
            .to_string();
        assert!(err.contains("x.toml") && err.contains("fy"), "{err}");
    }

    const KALIBR: &str = "\
cam0:
  T_cam_imu:
  - [0.0, -1.0, 0.0, 0.0]
  - [0.0, 0.0, -1.0, 0.01]
  - [1.0, 0.0, 0.0, -0.05]
  - [0.0, 0.0, 0.0, 1.0]
  camera_model: pinhole
  distortion_coeffs: [0.0082426, -0.0038525, 0.0045159, -0.0014883]
  distortion_model: equidistant
  intrinsics: [636.6533, 636.8863, 718.9655, 538.6638]
  resolution: [1440, 1080]
  rostopic: /camera/image_raw
";

    #[test]
    fn kalibr_camchain_imports() {
        let cal = Calibration::from_kalibr(KALIBR, Path::new("camchain.yaml")).unwrap();
        assert_eq!(cal.camera, lab());
        let e = cal.extrinsics.unwrap();
        // Camera looks along body x, sits 5 cm ahead and 1 cm up.
        assert!((e.rotation * Vector3::z() - Vector3::x()).norm() < 1e-12);
        assert!((e.translation - Vector3::new(0.05, 0.0, 0.01)).norm() < 1e-12);
    }

    #[test]
    fn kalibr_other_model_is_rejected() {
        let text = KALIBR.replace("equidistant", "radtan");
        let err = Calibration::from_kalibr(&text, Path::new("c.yaml"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("camera_model") && err.contains("radtan"),
            "{err}"
        );
    }

    #[test]
    fn opencv_filestorage_imports() {
        let text = "%YAML:1.0
---
image_width: 1440
image_height: 1080
K: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 636.6533, 0., 718.9655, 0., 636.8863, 538.6638, 0., 0., 1. ]
D: !!opencv-matrix
   rows: 4
   cols: 1
   dt: d
   data: [ 0.0082426, -0.0038525, 0.0045159, -0.0014883 ]
";
        let cal = Calibration::from_opencv_yaml(text, Path::new("fisheye.yaml")).unwrap();
        assert_eq!(cal.camera, lab());
        let json = r#"{"K": [[636.6533, 0, 718.9655], [0, 636.8863, 538.6638], [0, 0, 1]],
                       "D": [0.0082426, -0.0038525, 0.0045159, -0.0014883],
                       "width": 1440, "height": 1080}"#;
        let cal = Calibration::from_opencv_yaml(json, Path::new("fisheye.json")).unwrap();
        assert_eq!(cal.camera, lab());
        let missing = text.replace("D: ", "E: ");
        let err = Calibration::from_opencv_yaml(&missing, Path::new("f.yaml"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("`D`"), "{err}");
    }
}
