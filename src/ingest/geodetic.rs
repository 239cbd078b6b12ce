//! WGS-84 geodetic coordinates to a local north-east-down (NED) tangent plane, exactly.
//!
//! GPS fixes arrive as latitude φ, longitude λ and altitude h; the estimator wants metres in a
//! local Cartesian frame. The conversion goes through Earth-centred Earth-fixed (ECEF)
//! coordinates, with no small-angle approximation (NIMA TR8350.2, "Department of Defense World
//! Geodetic System 1984", §4 and Appendix B; Groves, "Principles of GNSS, Inertial, and
//! Multisensor Integrated Navigation Systems", 2nd ed., eqs. 2.112 and 2.150):
//!
//! ```text
//! R_E(φ) = a / √(1 − e² sin²φ)                       (transverse radius of curvature)
//! x = (R_E + h) cos φ cos λ
//! y = (R_E + h) cos φ sin λ
//! z = (R_E (1 − e²) + h) sin φ
//! NED = C_e^n(φ₀, λ₀) · (ECEF − ECEF₀)
//! C_e^n = [[−sin φ₀ cos λ₀, −sin φ₀ sin λ₀,  cos φ₀],
//!          [−sin λ₀,          cos λ₀,         0    ],
//!          [−cos φ₀ cos λ₀, −cos φ₀ sin λ₀, −sin φ₀]]
//! ```
//!
//! with a = 6 378 137 m and f = 1/298.257223563, e² = f (2 − f). The tangent plane is the one at
//! the first fix (φ₀, λ₀, h₀); "down" is along the ellipsoid normal there, so a point 1 km away
//! at the same altitude lies about d²/(2R) ≈ 8 cm "below" the plane, which is real geometry, not
//! an error.
//!
//! GPS_RAW_INT reports altitude above mean sea level, not above the ellipsoid. Using it as h
//! shifts every point by the geoid height N (within ±110 m), which changes horizontal distances
//! by a relative N/R ≤ 2·10⁻⁵ (2 cm per km) and vertical ones not at all: negligible for
//! differences over one flight, so no geoid model is applied.

use nalgebra::{Matrix3, Vector3};

/// WGS-84 semi-major axis a (m).
pub const WGS84_A_M: f64 = 6_378_137.0;
/// WGS-84 flattening f.
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;
/// WGS-84 first eccentricity squared e² = f (2 − f).
pub const WGS84_E2: f64 = WGS84_F * (2.0 - WGS84_F);

/// Why a geodetic position could not be converted.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum GeodeticError {
    /// Latitude outside [−90°, 90°], longitude outside [−180°, 180°] (a little slack for
    /// wrap-around is allowed: up to ±360°), or a non-finite value.
    #[error("geodetic position out of range: lat {lat_deg}°, lon {lon_deg}°, alt {alt_m} m")]
    OutOfRange {
        /// Latitude (deg).
        lat_deg: f64,
        /// Longitude (deg).
        lon_deg: f64,
        /// Altitude (m).
        alt_m: f64,
    },
}

fn check(lat_deg: f64, lon_deg: f64, alt_m: f64) -> Result<(), GeodeticError> {
    // Altitude bound: well beyond anything a vehicle flies, well inside where the formulas hold.
    let ok = lat_deg.is_finite()
        && lon_deg.is_finite()
        && alt_m.is_finite()
        && lat_deg.abs() <= 90.0
        && lon_deg.abs() <= 360.0
        && alt_m.abs() < 1.0e6;
    if ok {
        Ok(())
    } else {
        Err(GeodeticError::OutOfRange {
            lat_deg,
            lon_deg,
            alt_m,
        })
    }
}

/// Converts WGS-84 latitude, longitude (deg) and height (m) to ECEF coordinates (m).
pub fn geodetic_to_ecef_m(lat_deg: f64, lon_deg: f64, alt_m: f64) -> Result<Vector3<f64>, GeodeticError> {
    check(lat_deg, lon_deg, alt_m)?;
    let (sin_lat, cos_lat) = lat_deg.to_radians().sin_cos();
    let (sin_lon, cos_lon) = lon_deg.to_radians().sin_cos();
    let r_e = WGS84_A_M / (1.0 - WGS84_E2 * sin_lat * sin_lat).sqrt();
    Ok(Vector3::new(
        (r_e + alt_m) * cos_lat * cos_lon,
        (r_e + alt_m) * cos_lat * sin_lon,
        (r_e * (1.0 - WGS84_E2) + alt_m) * sin_lat,
    ))
}

/// The rotation C_e^n from ECEF to the NED frame at latitude and longitude (deg).
pub fn ecef_to_ned_rotation(lat_deg: f64, lon_deg: f64) -> Matrix3<f64> {
    let (sl, cl) = lat_deg.to_radians().sin_cos();
    let (so, co) = lon_deg.to_radians().sin_cos();
    Matrix3::new(
        -sl * co,
        -sl * so,
        cl, //
        -so,
        co,
        0.0, //
        -cl * co,
        -cl * so,
        -sl,
    )
}

/// A local tangent plane: NED coordinates (m) relative to an origin fix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalTangentPlane {
    /// The origin's latitude (deg), longitude (deg) and altitude (m).
    origin_lat_lon_alt: [f64; 3],
    /// The origin in ECEF (m).
    origin_ecef_m: Vector3<f64>,
    /// ECEF → NED at the origin.
    c_e_n: Matrix3<f64>,
}

impl LocalTangentPlane {
    /// The tangent plane whose origin is the fix (`lat_deg`, `lon_deg`, `alt_m`).
    pub fn new(lat_deg: f64, lon_deg: f64, alt_m: f64) -> Result<Self, GeodeticError> {
        Ok(Self {
            origin_lat_lon_alt: [lat_deg, lon_deg, alt_m],
            origin_ecef_m: geodetic_to_ecef_m(lat_deg, lon_deg, alt_m)?,
            c_e_n: ecef_to_ned_rotation(lat_deg, lon_deg),
        })
    }

    /// The origin's latitude (deg), longitude (deg) and altitude (m).
    pub fn origin(&self) -> [f64; 3] {
        self.origin_lat_lon_alt
    }

    /// North, east, down (m) of the fix (`lat_deg`, `lon_deg`, `alt_m`) from the origin.
    pub fn to_ned_m(&self, lat_deg: f64, lon_deg: f64, alt_m: f64) -> Result<[f64; 3], GeodeticError> {
        let d = geodetic_to_ecef_m(lat_deg, lon_deg, alt_m)? - self.origin_ecef_m;
        let n = self.c_e_n * d;
        Ok([n[0], n[1], n[2]])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn origin_maps_to_zero() {
        let ltp = LocalTangentPlane::new(47.3, 8.5, 420.0).unwrap();
        let n = ltp.to_ned_m(47.3, 8.5, 420.0).unwrap();
        assert!(n.iter().all(|v| v.abs() < 1e-9), "{n:?}");
    }

    #[test]
    fn rotation_is_orthonormal() {
        let c = ecef_to_ned_rotation(-33.9, 151.2);
        assert!((c * c.transpose() - Matrix3::identity()).norm() < 1e-15);
        assert!((c.determinant() - 1.0).abs() < 1e-15);
    }

    #[test]
    fn out_of_range_is_an_error() {
        assert!(matches!(
            geodetic_to_ecef_m(91.0, 0.0, 0.0),
            Err(GeodeticError::OutOfRange { .. })
        ));
        assert!(matches!(
            LocalTangentPlane::new(f64::NAN, 0.0, 0.0),
            Err(GeodeticError::OutOfRange { .. })
        ));
    }
}
