//! The quaternion helpers ingestion needs, on nalgebra's [`UnitQuaternion`]: events carry
//! attitudes as plain `[w, x, y, z]` arrays (body FRD → NED, Hamilton convention, as MAVLink's
//! ATTITUDE_QUATERNION), and these turn them into rotations.

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};

/// Below this norm (or when not finite) a quaternion is no rotation.
const MIN_NORM: f64 = 1e-6;

fn unit(q: [f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::new_unchecked(Quaternion::new(q[0], q[1], q[2], q[3]))
}

fn array(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

/// Normalises a quaternion (w, x, y, z); `None` when it is not finite or has (near) zero norm.
pub fn normalize_quaternion(q: [f64; 4]) -> Option<[f64; 4]> {
    let q = Quaternion::new(q[0], q[1], q[2], q[3]);
    let n = q.norm();
    (n.is_finite() && n >= MIN_NORM).then(|| array(&UnitQuaternion::new_normalize(q)))
}

/// Rotation matrix of the unit quaternion (w, x, y, z): applied to body vectors it gives NED ones.
pub fn rotation_from_quaternion(q: [f64; 4]) -> Matrix3<f64> {
    unit(q).to_rotation_matrix().into_inner()
}

/// `v` rotated by the unit quaternion `q` (w, x, y, z): q ⊗ v ⊗ q*.
pub fn rotate(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
    (unit(q) * Vector3::from(v)).into()
}

/// The body → NED quaternion (w, x, y, z) of ZYX Euler angles (rad): R = Rz(yaw) Ry(pitch)
/// Rx(roll), the aeronautical convention of MAVLink's ATTITUDE (nalgebra's `from_euler_angles`).
pub fn quaternion_from_euler_zyx(roll_rad: f64, pitch_rad: f64, yaw_rad: f64) -> [f64; 4] {
    array(&UnitQuaternion::from_euler_angles(roll_rad, pitch_rad, yaw_rad))
}

/// cos of half of 1°: quaternions closer than this are interpolated linearly.
const NLERP_MIN_COS_HALF_ANGLE: f64 = 0.999_961_923_064_171;

/// Spherical linear interpolation from unit quaternion `q0` (at `t = 0`) to `q1` (at `t = 1`)
/// along the shorter arc (q and −q are the same rotation); normalised linear interpolation when
/// the two are so close that slerp's formula loses precision.
pub fn slerp(q0: [f64; 4], q1: [f64; 4], t: f64) -> [f64; 4] {
    let (a, mut b) = (unit(q0), unit(q1));
    if a.coords.dot(&b.coords) < 0.0 {
        b = UnitQuaternion::new_unchecked(-b.into_inner());
    }
    // Between attitude samples the rotation is small: below 1° normalised linear interpolation
    // is within 3e-8 rad of the great arc (2.1e-8 at 1°; the error grows as the angle cubed) and
    // needs no acos.
    if a.coords.dot(&b.coords) > NLERP_MIN_COS_HALF_ANGLE {
        return array(&a.nlerp(&b, t));
    }
    match a.try_slerp(&b, t, 1e-9) {
        Some(q) => array(&q),
        None => array(&a.nlerp(&b, t)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Below 1° slerp interpolates linearly; the comment there says within 3e-8 rad of the great
    /// arc. Oracle: the closed-form rotation by t·Ω about the fixed axis.
    #[test]
    fn small_angles_stay_on_the_great_arc() {
        let omega = 0.99_f64.to_radians();
        let axis = Vector3::new(1.0, 2.0, -0.5).normalize();
        let q = |angle: f64| {
            let (s, c) = (0.5 * angle).sin_cos();
            [c, s * axis.x, s * axis.y, s * axis.z]
        };
        for k in 0..=20 {
            let t = k as f64 / 20.0;
            let got = unit(slerp(q(0.0), q(omega), t));
            let want = unit(q(t * omega));
            let err = got.angle_to(&want);
            assert!(err < 3e-8, "t = {t}: {err} rad off the arc");
        }
    }

    #[test]
    fn euler_quaternion_matches_the_zyx_rotation_matrix() {
        // Independent closed form: R = Rz(ψ) Ry(θ) Rx(φ).
        let (r, p, y) = (0.3_f64, -0.2_f64, 2.0_f64);
        let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, r.cos(), -r.sin(), 0.0, r.sin(), r.cos());
        let ry = Matrix3::new(p.cos(), 0.0, p.sin(), 0.0, 1.0, 0.0, -p.sin(), 0.0, p.cos());
        let rz = Matrix3::new(y.cos(), -y.sin(), 0.0, y.sin(), y.cos(), 0.0, 0.0, 0.0, 1.0);
        let expected = rz * ry * rx;
        let got = rotation_from_quaternion(quaternion_from_euler_zyx(r, p, y));
        assert!((got - expected).amax() < 1e-12, "{got} vs {expected}");
        let v = rotate(quaternion_from_euler_zyx(r, p, y), [1.0, 2.0, 3.0]);
        let w = expected * Vector3::new(1.0, 2.0, 3.0);
        assert!((Vector3::from(v) - w).amax() < 1e-12);
    }

    #[test]
    fn slerp_takes_the_short_arc_and_halves_the_angle() {
        let q0 = quaternion_from_euler_zyx(0.0, 0.0, 0.0);
        let q1 = quaternion_from_euler_zyx(0.0, 0.0, 1.0);
        let half = quaternion_from_euler_zyx(0.0, 0.0, 0.5);
        for q in [slerp(q0, q1, 0.5), slerp(q0, q1.map(|v| -v), 0.5)] {
            let d: f64 = q.iter().zip(&half).map(|(a, b)| a * b).sum();
            assert!((d.abs() - 1.0).abs() < 1e-12, "{q:?}");
        }
        // Nearly equal quaternions fall back to nlerp and stay unit.
        let q2 = quaternion_from_euler_zyx(0.0, 0.0, 1e-12);
        let q = slerp(q0, q2, 0.5);
        assert!((q.iter().map(|v| v * v).sum::<f64>() - 1.0).abs() < 1e-12);
        assert!(normalize_quaternion([0.0; 4]).is_none());
        assert!(normalize_quaternion([f64::NAN, 0.0, 0.0, 1.0]).is_none());
    }
}
