//! Small fixed-size vector helpers (millimetres, degrees).

/// A 3-vector.
pub type V3 = [f32; 3];

/// `a + b`.
pub fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
/// `a - b`.
pub fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
/// `a * s`.
pub fn scale(a: V3, s: f32) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
/// Dot product.
pub fn dot(a: V3, b: V3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
/// Cross product.
pub fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
/// Euclidean norm.
pub fn norm(a: V3) -> f32 {
    dot(a, a).sqrt()
}
/// `a / |a|` (zero stays zero).
pub fn normalize(a: V3) -> V3 {
    let n = norm(a);
    if n > 0.0 {
        scale(a, 1.0 / n)
    } else {
        a
    }
}
/// Horizontal distance between two points.
pub fn dist_xy(a: V3, b: V3) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}
/// Rotate `v` about z by `yaw` degrees.
pub fn rot_z(v: V3, yaw_deg: f32) -> V3 {
    let (s, c) = yaw_deg.to_radians().sin_cos();
    [c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]]
}
/// Rotate `v` about y by `tilt` degrees (tilting the x axis towards z).
pub fn rot_y(v: V3, tilt_deg: f32) -> V3 {
    let (s, c) = tilt_deg.to_radians().sin_cos();
    [c * v[0] + s * v[2], v[1], -s * v[0] + c * v[2]]
}
/// Wrap an angle in degrees to `(-180, 180]`.
pub fn wrap_deg(a: f32) -> f32 {
    let mut x = a % 360.0;
    if x > 180.0 {
        x -= 360.0;
    } else if x <= -180.0 {
        x += 360.0;
    }
    x
}
/// Move `from` towards `to` by at most `max_step` (Euclidean).
pub fn step_towards(from: V3, to: V3, max_step: f32) -> V3 {
    let d = sub(to, from);
    let n = norm(d);
    if n <= max_step || n == 0.0 {
        d
    } else {
        scale(d, max_step / n)
    }
}
