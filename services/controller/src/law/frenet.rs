//! The contour controller's geometry: the Frenet-Serret frame of the
//! reference (the paper's eq. 3), the frame kept through straight
//! stretches, and the sliding-mode correction `Jd^T J^T i_TNB` with its
//! switching function (section III-B, eqs. 14 to 22).

use nalgebra::{Matrix3, Vector3};

/// What to do with the TNB frame while the reference has no curvature.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum FramePolicy {
    /// Keep the last valid frame unchanged.
    #[default]
    Hold,
    /// Keep the last valid frame but turn it so T follows the reference velocity
    /// (the smallest rotation of the kept normal); unchanged at standstill.
    Transport,
}

/// Result of [`contour_correction`].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Contour {
    /// `Jd^T J^T i_tnb` [A].
    pub cc_term_a: Vector3<f64>,
    /// `sum_m |(Jd^T J^T)[j][m]| k_m` [A].
    pub cc_bound_a: Vector3<f64>,
    /// `J e` [m].
    pub e_tnb_m: Vector3<f64>,
    /// `J de + C J e` [m/s].
    pub s_tnb_m_s: Vector3<f64>,
}

/// Frenet-Serret frame of a reference with velocity `v` and acceleration `a`,
/// as the matrix with rows T, N, B (so `J x` gives TNB components of `x`).
///
/// `T = v/|v|`, `B = v x a / |v x a|`, `N = B x T`. `None` when
/// `|v x a| < min_curvature` (straight segment, standstill) or on non-finite
/// input: there is no normal then.
pub fn tnb_frame(v: &Vector3<f64>, a: &Vector3<f64>, min_curvature: f64) -> Option<Matrix3<f64>> {
    let speed = v.norm();
    let vxa = v.cross(a);
    let vxa_norm = vxa.norm();
    // Written so that NaN fails every test.
    if !(speed.is_finite()
        && vxa_norm.is_finite()
        && speed > 0.0
        && vxa_norm > 0.0
        && vxa_norm >= min_curvature)
    {
        return None;
    }
    let t = v / speed;
    let b = vxa / vxa_norm;
    // B is orthogonal to v up to rounding; renormalising N keeps J orthonormal
    // to machine precision.
    let n = b.cross(&t).normalize();
    let frame = Matrix3::from_rows(&[t.transpose(), n.transpose(), b.transpose()]);
    frame.iter().all(|x| x.is_finite()).then_some(frame)
}

/// The frame `held` turned so that its T lies along `v`: the kept normal (or
/// binormal, whichever lies closer to the plane normal to `v`) is projected onto
/// that plane. `None` at standstill.
pub(super) fn transport_frame(held: &Matrix3<f64>, v: &Vector3<f64>) -> Option<Matrix3<f64>> {
    let speed = v.norm();
    if !(speed.is_finite() && speed > 0.0) {
        return None;
    }
    let t = v / speed;
    let n_old: Vector3<f64> = held.row(1).transpose();
    let b_old: Vector3<f64> = held.row(2).transpose();
    let pn = n_old - t * t.dot(&n_old);
    let pb = b_old - t * t.dot(&b_old);
    // |pn|^2 + |pb|^2 >= 1 for orthonormal N, B, so the larger is >= 1/sqrt(2).
    let (n, b) = if pn.norm() >= pb.norm() {
        let n = pn.normalize();
        (n, t.cross(&n))
    } else {
        let b = pb.normalize();
        (b.cross(&t), b)
    };
    let frame = Matrix3::from_rows(&[t.transpose(), n.transpose(), b.transpose()]);
    frame.iter().all(|x| x.is_finite()).then_some(frame)
}

/// Switching function: sat(s/phi) for phi > 0, else sign(s) with sign(0) = 0
/// (`f64::signum(0.0)` is 1, which would kick an axis that has no error).
pub(super) fn switching(s: f64, phi_m_s: f64) -> f64 {
    if phi_m_s > 0.0 {
        (s / phi_m_s).clamp(-1.0, 1.0)
    } else if s > 0.0 {
        1.0
    } else if s < 0.0 {
        -1.0
    } else {
        0.0
    }
}

/// The contour controller's sliding-mode correction.
///
/// `frame`: rows T, N, B. `jd_m_rad`: platform velocity per rotor velocity at
/// the measured pose (`J_delta / N`). `e_m = x - x_ref`, `de_m_s = xdot - v_ref`.
/// `c_per_s`, `k_a`: cT, cN, cB and kT, kN, kB. `boundary_layer_m_s`: see
/// [`switching`]. Returns `cc_term = Jd^T J^T i_tnb`, `i_tnb = -k sw(s)`,
/// `s = J de + C J e`, and the per-joint bound of |cc_term|.
pub fn contour_correction(
    frame: &Matrix3<f64>,
    jd_m_rad: &Matrix3<f64>,
    e_m: &Vector3<f64>,
    de_m_s: &Vector3<f64>,
    c_per_s: &Vector3<f64>,
    k_a: &Vector3<f64>,
    boundary_layer_m_s: f64,
) -> Contour {
    let e_tnb = frame * e_m;
    let de_tnb = frame * de_m_s;
    let s = de_tnb + c_per_s.component_mul(&e_tnb);
    let i_tnb = Vector3::new(
        -k_a.x * switching(s.x, boundary_layer_m_s),
        -k_a.y * switching(s.y, boundary_layer_m_s),
        -k_a.z * switching(s.z, boundary_layer_m_s),
    );
    // TNB "current" -> platform space (J^T) -> joints (Jd^T, the transpose of
    // the velocity map carries forces back to the joints).
    let to_joints = jd_m_rad.transpose() * frame.transpose();
    Contour {
        cc_term_a: to_joints * i_tnb,
        cc_bound_a: to_joints.abs() * k_a,
        e_tnb_m: e_tnb,
        s_tnb_m_s: s,
    }
}
