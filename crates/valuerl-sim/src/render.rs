//! A small CPU z-buffer rasteriser for scenes made of boxes.
//!
//! Pinhole cameras, flat Lambert shading with one directional light plus ambient, back-face
//! culling and a per-pixel depth test. Deterministic (no threads, no SIMD-dependent rounding
//! beyond IEEE `f32`), so frames are byte-identical across runs.

use crate::math::{cross, dot, normalize, rot_y, rot_z, sub, V3};
use valuerl_core::Image;

/// A coloured box: centre (mm), half extents (mm), yaw about z then tilt about the box's y.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoxPrim {
    /// Centre in world coordinates (mm).
    pub center: V3,
    /// Half extents along the box's own axes (mm).
    pub half: V3,
    /// Rotation about the world z axis (degrees).
    pub yaw_deg: f32,
    /// Rotation about the box's y axis, applied before the yaw (degrees).
    pub tilt_deg: f32,
    /// Base colour.
    pub color: [u8; 3],
}

impl BoxPrim {
    /// An axis-aligned box.
    pub fn aabb(center: V3, half: V3, color: [u8; 3]) -> Self {
        BoxPrim {
            center,
            half,
            yaw_deg: 0.0,
            tilt_deg: 0.0,
            color,
        }
    }
}

/// A pinhole camera looking from `eye` at `target`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// Eye position (mm).
    pub eye: V3,
    /// Point looked at (mm).
    pub target: V3,
    /// Vertical field of view (degrees).
    pub fov_deg: f32,
}

/// Reusable buffers for rendering (keeps the hot loop allocation-free).
#[derive(Debug, Default, Clone)]
pub struct Rasterizer {
    depth: Vec<f32>,
}

const LIGHT: V3 = [0.35, -0.45, 0.82];
const BACKGROUND: [u8; 3] = [52, 58, 70];
const NEAR_MM: f32 = 5.0;

impl Rasterizer {
    /// Render `prims` seen by `cam` into `out` (its size decides the resolution).
    pub fn render(&mut self, cam: &Camera, prims: &[BoxPrim], out: &mut Image) {
        let (w, h) = (out.width as usize, out.height as usize);
        for px in out.rgb.chunks_exact_mut(3) {
            px.copy_from_slice(&BACKGROUND);
        }
        self.depth.clear();
        self.depth.resize(w * h, f32::INFINITY);
        let fwd = normalize(sub(cam.target, cam.eye));
        let world_up = if fwd[2].abs() > 0.99 {
            [0.0, 1.0, 0.0]
        } else {
            [0.0, 0.0, 1.0]
        };
        let right = normalize(cross(fwd, world_up));
        let up = cross(right, fwd);
        let f = (h as f32 / 2.0) / (cam.fov_deg.to_radians() / 2.0).tan();
        let light = normalize(LIGHT);
        for p in prims {
            // 8 corners in world coordinates, then camera coordinates.
            let mut cam_pts = [[0.0f32; 3]; 8];
            let mut world_pts = [[0.0f32; 3]; 8];
            for (i, (cp, wp)) in cam_pts.iter_mut().zip(world_pts.iter_mut()).enumerate() {
                let local = [
                    if i & 1 == 0 { -p.half[0] } else { p.half[0] },
                    if i & 2 == 0 { -p.half[1] } else { p.half[1] },
                    if i & 4 == 0 { -p.half[2] } else { p.half[2] },
                ];
                let wv = rot_z(rot_y(local, p.tilt_deg), p.yaw_deg);
                *wp = [
                    wv[0] + p.center[0],
                    wv[1] + p.center[1],
                    wv[2] + p.center[2],
                ];
                let d = sub(*wp, cam.eye);
                *cp = [dot(d, right), dot(d, up), dot(d, fwd)];
            }
            // Faces as corner quads (counter-clockwise seen from outside).
            const FACES: [[usize; 4]; 6] = [
                [0, 2, 6, 4],
                [1, 5, 7, 3],
                [0, 4, 5, 1],
                [2, 3, 7, 6],
                [0, 1, 3, 2],
                [4, 6, 7, 5],
            ];
            for face in FACES {
                let a = world_pts[face[0]];
                let n = normalize(cross(
                    sub(world_pts[face[1]], a),
                    sub(world_pts[face[2]], a),
                ));
                if dot(n, sub(cam.eye, a)) <= 0.0 {
                    continue; // back face
                }
                let shade = 0.45 + 0.55 * dot(n, light).max(0.0);
                let color = [
                    (p.color[0] as f32 * shade).min(255.0) as u8,
                    (p.color[1] as f32 * shade).min(255.0) as u8,
                    (p.color[2] as f32 * shade).min(255.0) as u8,
                ];
                let q = face.map(|i| cam_pts[i]);
                if q.iter().any(|v| v[2] < NEAR_MM) {
                    continue;
                }
                let s = q.map(|v| {
                    [
                        w as f32 / 2.0 + f * v[0] / v[2],
                        h as f32 / 2.0 - f * v[1] / v[2],
                        v[2],
                    ]
                });
                self.triangle(s[0], s[1], s[2], color, w, h, out);
                self.triangle(s[0], s[2], s[3], color, w, h, out);
            }
        }
    }

    /// Render `prims` from each camera into a new `size` x `size` image.
    pub fn render_views(&mut self, cams: &[Camera], prims: &[BoxPrim], size: u32) -> Vec<Image> {
        cams.iter()
            .map(|cam| {
                let mut img = Image::new(size, size);
                self.render(cam, prims, &mut img);
                img
            })
            .collect()
    }

    #[allow(clippy::too_many_arguments)]
    fn triangle(
        &mut self,
        a: V3,
        b: V3,
        c: V3,
        color: [u8; 3],
        w: usize,
        h: usize,
        out: &mut Image,
    ) {
        let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
        if area.abs() < 1e-9 {
            return;
        }
        let min_x = a[0].min(b[0]).min(c[0]).floor().max(0.0) as usize;
        let max_x = (a[0].max(b[0]).max(c[0]).ceil() as isize).min(w as isize - 1);
        let min_y = a[1].min(b[1]).min(c[1]).floor().max(0.0) as usize;
        let max_y = (a[1].max(b[1]).max(c[1]).ceil() as isize).min(h as isize - 1);
        if max_x < 0 || max_y < 0 {
            return;
        }
        let (iz_a, iz_b, iz_c) = (1.0 / a[2], 1.0 / b[2], 1.0 / c[2]);
        let inv_area = 1.0 / area;
        for y in min_y..=max_y as usize {
            let py = y as f32 + 0.5;
            for x in min_x..=max_x as usize {
                let px = x as f32 + 0.5;
                let w0 = ((b[0] - px) * (c[1] - py) - (b[1] - py) * (c[0] - px)) * inv_area;
                let w1 = ((c[0] - px) * (a[1] - py) - (c[1] - py) * (a[0] - px)) * inv_area;
                let w2 = 1.0 - w0 - w1;
                if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                    continue;
                }
                // Perspective-correct depth: interpolate 1/z in screen space.
                let z = 1.0 / (w0 * iz_a + w1 * iz_b + w2 * iz_c);
                let i = y * w + x;
                if z < self.depth[i] {
                    self.depth[i] = z;
                    out.rgb[i * 3..i * 3 + 3].copy_from_slice(&color);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_in_front_is_drawn_and_occludes() {
        let cam = Camera {
            eye: [0.0, -300.0, 200.0],
            target: [0.0, 0.0, 0.0],
            fov_deg: 50.0,
        };
        let mut r = Rasterizer::default();
        let mut img = Image::new(32, 32);
        let red = BoxPrim::aabb([0.0, 0.0, 20.0], [30.0, 30.0, 20.0], [220, 30, 30]);
        r.render(&cam, &[red], &mut img);
        let center = &img.rgb[(16 * 32 + 16) * 3..(16 * 32 + 16) * 3 + 3];
        assert!(center[0] > 80 && center[1] < 40, "{center:?}");
        // A blue box between camera and red box hides it.
        let blue = BoxPrim::aabb([0.0, -150.0, 100.0], [40.0, 10.0, 40.0], [30, 30, 220]);
        r.render(&cam, &[red, blue], &mut img);
        let center = &img.rgb[(16 * 32 + 16) * 3..(16 * 32 + 16) * 3 + 3];
        assert!(center[2] > 80 && center[0] < 40, "{center:?}");
        // Order of primitives does not matter (depth test).
        let mut img2 = Image::new(32, 32);
        r.render(&cam, &[blue, red], &mut img2);
        assert_eq!(img, img2);
    }
}
