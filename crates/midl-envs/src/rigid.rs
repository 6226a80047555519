//! Mass properties of the geometric primitives the native domains' bodies are made of, as
//! MuJoCo derives them from a geom's shape (a uniform density; a `mass` attribute fixes the
//! density, otherwise it is MuJoCo's default 1000 kg/m³).

use std::f64::consts::PI;

/// MuJoCo's default geom density, kg/m³, for geoms without a `mass` attribute.
pub(crate) const DEFAULT_DENSITY: f64 = 1000.0;

/// Volume of a capsule: a cylinder of `length` (the `fromto` segment) and `radius`, capped by
/// two hemispheres.
pub(crate) fn capsule_volume(radius: f64, length: f64) -> f64 {
    PI * radius * radius * length + 4.0 / 3.0 * PI * radius.powi(3)
}

/// Volume of a sphere.
pub(crate) fn sphere_volume(radius: f64) -> f64 {
    4.0 / 3.0 * PI * radius.powi(3)
}

/// Moment of inertia of a capsule of total `mass` about an axis through its centre,
/// perpendicular to its segment: the cylinder part `m_c (h²/12 + r²/4)` plus the two
/// hemispheres `m_s (2r²/5 + h²/4 + 3hr/8)`, the masses split by volume.
pub(crate) fn capsule_inertia(mass: f64, radius: f64, length: f64) -> f64 {
    let (r, h) = (radius, length);
    let v_cyl = PI * r * r * h;
    let v_sph = 4.0 / 3.0 * PI * r.powi(3);
    let density = mass / (v_cyl + v_sph);
    let (m_cyl, m_sph) = (density * v_cyl, density * v_sph);
    m_cyl * (h * h / 12.0 + r * r / 4.0)
        + m_sph * (2.0 * r * r / 5.0 + h * h / 4.0 + 3.0 * h * r / 8.0)
}

/// Moment of inertia of a solid sphere about an axis through its centre, `2 m r² / 5`.
pub(crate) fn sphere_inertia(mass: f64, radius: f64) -> f64 {
    0.4 * mass * radius * radius
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn capsule_tends_to_a_rod_and_to_a_sphere() {
        // A very thin capsule is a rod, m L² / 12.
        let rod = capsule_inertia(2.0, 1e-6, 3.0);
        assert!((rod - 2.0 * 9.0 / 12.0).abs() < 1e-5, "{rod}");
        // A zero-length capsule is a sphere, 2 m r² / 5.
        let ball = capsule_inertia(2.0, 0.5, 0.0);
        assert!((ball - sphere_inertia(2.0, 0.5)).abs() < 1e-15, "{ball}");
        assert!((capsule_volume(0.5, 0.0) - sphere_volume(0.5)).abs() < 1e-15);
        assert!((capsule_volume(1.0, 2.0) - (2.0 * PI + 4.0 / 3.0 * PI)).abs() < 1e-12);
    }
}
