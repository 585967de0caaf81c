//! Bounding volume hierarchy over triangles: binned surface-area-heuristic
//! build, iterative nearest-child-first traversal, watertight ray-triangle
//! test.
//!
//! Storage is f32 (positions as given). Two query precisions:
//! [`Bvh::intersect`] and [`Bvh::occluded`] run in f32 (the precompute's
//! visibility rays); [`Bvh::intersect_f64`] runs the same traversal and
//! triangle test in f64 on the f32 vertices converted exactly (the reference
//! renderer, which walks every boundary crossing of a ray).
//!
//! Ray-triangle test: Woop, Benthin and Wald, "Watertight Ray/Triangle
//! Intersection" (JCGT 2(1), 2013). The ray is sheared so that it runs along
//! +z; the three 2D edge functions of the triangle around the ray are
//! computed with the same operands for both triangles sharing an edge, so
//! they are exactly negated there: a ray through an edge or a vertex of a
//! closed mesh never slips between its triangles. A ray exactly on an edge
//! (an edge function exactly 0) hits both triangles; in f32, zero edge
//! functions are recomputed in f64 first, as the paper does.
//!
//! Box test: the slab test with the exit distance scaled by `1 + 2 gamma(3)`
//! (Ize, "Robust BVH Ray Traversal", JCGT 2(2), 2013), so rounding never
//! culls a box the ray touches; a direction component of 0 uses a finite
//! huge reciprocal, so a ray lying in a box face's plane is kept (never NaN).
//!
//! Input rules: triangles with an index out of range or a non-finite vertex
//! are dropped (never hit); degenerate triangles (zero area) are kept but
//! never hit (their determinant is 0); an empty input gives an empty
//! hierarchy that nothing hits. Rays with a zero or non-finite direction or
//! a non-finite origin hit nothing.

use glam::{DVec3, Vec3};

/// Bins per axis of the SAH sweep.
const BINS: usize = 16;
/// Nodes at this depth become leaves whatever their size, so that the
/// traversal stack ([`STACK`] entries, one push per level) never overflows.
const MAX_DEPTH: usize = 60;
/// Traversal stack size.
const STACK: usize = 64;
/// Nodes with at most this many triangles may become leaves (when the SAH
/// says a split does not pay); larger ones are always split (unless all their
/// centroids coincide).
const MAX_LEAF: usize = 8;
/// Cost of one traversal step relative to one triangle test (SAH).
const TRAVERSAL_COST: f32 = 0.5;

/// `1 + 2 gamma(3)` in f32 (`gamma(n) = n u / (1 - n u)`, `u = 2^-24`).
const ROBUST_F32: f32 = 1.0 + 2.0 * (3.0 * f32::EPSILON * 0.5) / (1.0 - 3.0 * f32::EPSILON * 0.5);
/// `1 + 2 gamma(3)` in f64.
const ROBUST_F64: f64 = 1.0 + 2.0 * (3.0 * f64::EPSILON * 0.5) / (1.0 - 3.0 * f64::EPSILON * 0.5);

/// The closest hit of an f32 ray query.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Ray parameter of the hit: the point is `origin + t * dir` (in units of
    /// `dir`'s length, mm for a unit direction).
    pub t: f32,
    /// Index of the triangle in the input slice.
    pub triangle: u32,
    /// Barycentric weight of the triangle's vertex 1.
    pub u: f32,
    /// Barycentric weight of the triangle's vertex 2 (vertex 0 has `1 - u - v`).
    pub v: f32,
    /// Whether the ray hits the front face: the geometric normal
    /// `(p1 - p0) x (p2 - p0)` points against `dir` (counter-clockwise seen
    /// from the ray's origin).
    pub front: bool,
}

/// The closest hit of an f64 ray query ([`Bvh::intersect_f64`]); fields as in [`Hit`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit64 {
    /// Ray parameter of the hit (the point is `origin + t * dir`).
    pub t: f64,
    /// Index of the triangle in the input slice.
    pub triangle: u32,
    /// Barycentric weight of the triangle's vertex 1.
    pub u: f64,
    /// Barycentric weight of the triangle's vertex 2.
    pub v: f64,
    /// Whether the ray hits the front face (see [`Hit::front`]).
    pub front: bool,
}

/// A node: its bounds and either two children (`count == 0`, children at
/// `first` and `first + 1`) or a leaf of `count` triangles from `first`.
#[derive(Clone, Copy, Debug)]
struct Node {
    lo: Vec3,
    hi: Vec3,
    first: u32,
    count: u32,
}

/// A bounding volume hierarchy over a triangle soup (f32 storage). Immutable
/// once built, so `Send + Sync`: share one across threads by reference.
#[derive(Clone, Debug, Default)]
pub struct Bvh {
    nodes: Vec<Node>,
    /// Triangle vertices in leaf order.
    tris: Vec<[Vec3; 3]>,
    /// Input index of each triangle in leaf order.
    ids: Vec<u32>,
}

/// Axis-aligned bounds being grown.
#[derive(Clone, Copy)]
struct Aabb {
    lo: Vec3,
    hi: Vec3,
}

impl Aabb {
    const EMPTY: Aabb = Aabb { lo: Vec3::splat(f32::INFINITY), hi: Vec3::splat(f32::NEG_INFINITY) };

    fn grow(&mut self, p: Vec3) {
        self.lo = self.lo.min(p);
        self.hi = self.hi.max(p);
    }

    fn join(&mut self, o: &Aabb) {
        self.lo = self.lo.min(o.lo);
        self.hi = self.hi.max(o.hi);
    }

    /// Half the surface area (0 for an empty box).
    fn half_area(&self) -> f32 {
        let e = (self.hi - self.lo).max(Vec3::ZERO);
        e.x * e.y + e.y * e.z + e.z * e.x
    }
}

impl Bvh {
    /// Builds the hierarchy over `triangles` (vertex indices into
    /// `positions`), by binned SAH. Never fails: see the module doc for what
    /// happens to invalid triangles.
    pub fn new(positions: &[Vec3], triangles: &[[u32; 3]]) -> Bvh {
        let mut tris = Vec::with_capacity(triangles.len());
        let mut ids = Vec::with_capacity(triangles.len());
        for (n, t) in triangles.iter().enumerate() {
            if t.iter().any(|&i| i as usize >= positions.len()) || n > u32::MAX as usize {
                continue;
            }
            let v = t.map(|i| positions[i as usize]);
            if v.iter().all(|p| p.is_finite()) {
                tris.push(v);
                ids.push(n as u32);
            }
        }
        if tris.is_empty() {
            return Bvh::default();
        }
        let boxes: Vec<Aabb> = tris
            .iter()
            .map(|t| {
                let mut b = Aabb::EMPTY;
                t.iter().for_each(|p| b.grow(*p));
                b
            })
            .collect();
        let centroids: Vec<Vec3> = boxes.iter().map(|b| 0.5 * (b.lo + b.hi)).collect();
        let mut order: Vec<u32> = (0..tris.len() as u32).collect();
        let mut nodes = vec![Node { lo: Vec3::ZERO, hi: Vec3::ZERO, first: 0, count: 0 }];
        // (node, start, end, depth) still to be filled in.
        let mut work = vec![(0usize, 0usize, tris.len(), 0usize)];
        while let Some((node, start, end, depth)) = work.pop() {
            let (mut bounds, mut cbounds) = (Aabb::EMPTY, Aabb::EMPTY);
            for &k in &order[start..end] {
                bounds.join(&boxes[k as usize]);
                cbounds.grow(centroids[k as usize]);
            }
            nodes[node].lo = bounds.lo;
            nodes[node].hi = bounds.hi;
            let count = end - start;
            let leaf = |nodes: &mut Vec<Node>| {
                nodes[node].first = start as u32;
                nodes[node].count = count as u32;
            };
            let extent = cbounds.hi - cbounds.lo;
            if count <= 1 || depth >= MAX_DEPTH || extent.max_element() <= 0.0 {
                leaf(&mut nodes);
                continue;
            }
            let bin_of = |axis: usize, c: Vec3| -> usize {
                let f = (c[axis] - cbounds.lo[axis]) * (BINS as f32 / extent[axis]);
                (f.max(0.0) as usize).min(BINS - 1)
            };
            // Best (cost, axis, first bin of the right side) over all axes.
            let mut best: Option<(f32, usize, usize)> = None;
            for axis in 0..3 {
                if extent[axis] <= 0.0 {
                    continue;
                }
                let mut bins = [(Aabb::EMPTY, 0usize); BINS];
                for &k in &order[start..end] {
                    let b = &mut bins[bin_of(axis, centroids[k as usize])];
                    b.0.join(&boxes[k as usize]);
                    b.1 += 1;
                }
                // Right-to-left sweep of areas and counts.
                let mut right = [(0.0f32, 0usize); BINS];
                let (mut acc, mut n) = (Aabb::EMPTY, 0);
                for i in (1..BINS).rev() {
                    acc.join(&bins[i].0);
                    n += bins[i].1;
                    right[i] = (acc.half_area(), n);
                }
                let (mut acc, mut n) = (Aabb::EMPTY, 0);
                for split in 1..BINS {
                    acc.join(&bins[split - 1].0);
                    n += bins[split - 1].1;
                    let (ra, rn) = right[split];
                    if n == 0 || rn == 0 {
                        continue;
                    }
                    let cost = acc.half_area() * n as f32 + ra * rn as f32;
                    if best.is_none_or(|b| cost < b.0) {
                        best = Some((cost, axis, split));
                    }
                }
            }
            let area = bounds.half_area();
            let split_cost = best.map(|b| TRAVERSAL_COST + if area > 0.0 { b.0 / area } else { count as f32 });
            if count <= MAX_LEAF && split_cost.is_none_or(|c| c >= count as f32) {
                leaf(&mut nodes);
                continue;
            }
            let slice = &mut order[start..end];
            let mid = match best {
                Some((_, axis, split)) => {
                    // In-place partition: bins below `split` to the left.
                    let mut i = 0;
                    for j in 0..slice.len() {
                        if bin_of(axis, centroids[slice[j] as usize]) < split {
                            slice.swap(i, j);
                            i += 1;
                        }
                    }
                    i
                }
                None => 0,
            };
            let mid = if mid == 0 || mid == count {
                // No useful bin split: median along the widest centroid axis.
                let axis = if extent.x >= extent.y && extent.x >= extent.z {
                    0
                } else if extent.y >= extent.z {
                    1
                } else {
                    2
                };
                slice.select_nth_unstable_by(count / 2, |a, b| {
                    centroids[*a as usize][axis].total_cmp(&centroids[*b as usize][axis])
                });
                count / 2
            } else {
                mid
            };
            let left = nodes.len();
            nodes.push(Node { lo: Vec3::ZERO, hi: Vec3::ZERO, first: 0, count: 0 });
            nodes.push(Node { lo: Vec3::ZERO, hi: Vec3::ZERO, first: 0, count: 0 });
            nodes[node].first = left as u32;
            nodes[node].count = 0;
            work.push((left + 1, start + mid, end, depth + 1));
            work.push((left, start, start + mid, depth + 1));
        }
        let tris = order.iter().map(|&k| tris[k as usize]).collect();
        let ids = order.iter().map(|&k| ids[k as usize]).collect();
        Bvh { nodes, tris, ids }
    }

    /// Number of triangles held (the valid ones of the input).
    pub fn triangle_count(&self) -> usize {
        self.tris.len()
    }

    /// Whether the hierarchy holds no triangle (nothing can be hit).
    pub fn is_empty(&self) -> bool {
        self.tris.is_empty()
    }

    /// Bounds `(min, max)` of all triangles held, or `None` when empty.
    pub fn bounds(&self) -> Option<(Vec3, Vec3)> {
        self.nodes.first().map(|n| (n.lo, n.hi))
    }

    /// The closest hit with `t_min < t < t_max` along `origin + t * dir`
    /// (`dir` need not be unit; `t` is in its units), in f32.
    pub fn intersect(&self, origin: Vec3, dir: Vec3, t_min: f32, t_max: f32) -> Option<Hit> {
        let ray = Ray32::new(origin, dir, t_min, t_max)?;
        let mut q = Closest32 { ray, best: None, front_only: false };
        self.traverse(&mut q);
        q.best.map(|(k, t, u, v, front)| Hit { t, triangle: self.ids[k], u, v, front })
    }

    /// The closest front-facing hit with `t_min < t < t_max` (back faces are
    /// passed through, as a rasteriser that culls them sees the scene, and
    /// as the reference's camera rays enter the object), in f32.
    pub fn intersect_front(&self, origin: Vec3, dir: Vec3, t_min: f32, t_max: f32) -> Option<Hit> {
        let ray = Ray32::new(origin, dir, t_min, t_max)?;
        let mut q = Closest32 { ray, best: None, front_only: true };
        self.traverse(&mut q);
        q.best.map(|(k, t, u, v, front)| Hit { t, triangle: self.ids[k], u, v, front })
    }

    /// Whether anything is hit with `t_min < t < t_max` (stops at the first hit found), in f32.
    pub fn occluded(&self, origin: Vec3, dir: Vec3, t_min: f32, t_max: f32) -> bool {
        let Some(ray) = Ray32::new(origin, dir, t_min, t_max) else { return false };
        let mut q = Any32 { ray, hit: false };
        self.traverse(&mut q);
        q.hit
    }

    /// [`Bvh::intersect`] in f64: the ray, the box tests and the triangle
    /// test in double precision on the (exactly converted) f32 vertices.
    pub fn intersect_f64(&self, origin: DVec3, dir: DVec3, t_min: f64, t_max: f64) -> Option<Hit64> {
        let ray = Ray64::new(origin, dir, t_min, t_max)?;
        let mut q = Closest64 { ray, best: None };
        self.traverse(&mut q);
        q.best.map(|(k, t, u, v, front)| Hit64 { t, triangle: self.ids[k], u, v, front })
    }

    /// Nearest-child-first traversal with a fixed stack; `q` decides which
    /// boxes are entered and what a leaf does.
    fn traverse<Q: Query>(&self, q: &mut Q) {
        let Some(root) = self.nodes.first() else { return };
        if q.enter(root).is_none() {
            return;
        }
        let mut stack = [(0u32, 0.0f64); STACK];
        let mut sp = 0;
        let mut node = 0usize;
        loop {
            let n = &self.nodes[node];
            if n.count > 0 {
                let (first, count) = (n.first as usize, n.count as usize);
                if q.leaf(&self.tris[first..first + count], first) {
                    return;
                }
            } else {
                let (a, b) = (n.first as usize, n.first as usize + 1);
                match (q.enter(&self.nodes[a]), q.enter(&self.nodes[b])) {
                    (Some(ta), Some(tb)) => {
                        let (near, far, tf) = if ta <= tb { (a, b, tb) } else { (b, a, ta) };
                        stack[sp] = (far as u32, tf);
                        sp += 1;
                        node = near;
                        continue;
                    }
                    (Some(_), None) => {
                        node = a;
                        continue;
                    }
                    (None, Some(_)) => {
                        node = b;
                        continue;
                    }
                    (None, None) => {}
                }
            }
            // Pop the next node whose box starts before the best hit so far.
            loop {
                if sp == 0 {
                    return;
                }
                sp -= 1;
                let (next, t) = stack[sp];
                if t <= q.t_max() {
                    node = next as usize;
                    break;
                }
            }
        }
    }
}

/// What a traversal asks of a query.
trait Query {
    /// The entry distance into the box, if the ray meets it within the current `(t_min, t_max)`.
    fn enter(&self, n: &Node) -> Option<f64>;
    /// The current far limit (the best hit so far).
    fn t_max(&self) -> f64;
    /// Tests a leaf's triangles (`first` is the leaf-order index of the
    /// first); returns `true` to stop the traversal.
    fn leaf(&mut self, tris: &[[Vec3; 3]], first: usize) -> bool;
}

/// Reciprocal of a direction component, huge but finite where it is 0 (or tiny).
fn recip32(d: f32) -> f32 {
    let r = 1.0 / d;
    if r.is_finite() { r } else { f32::MAX.copysign(d) }
}

fn recip64(d: f64) -> f64 {
    let r = 1.0 / d;
    if r.is_finite() { r } else { f64::MAX.copysign(d) }
}

/// An f32 ray prepared for the box and triangle tests.
struct Ray32 {
    o: Vec3,
    inv: Vec3,
    t_min: f32,
    t_max: f32,
    /// Permuted axes: `kz` the largest |dir| component.
    k: [usize; 3],
    /// Shear `(d[kx] / d[kz], d[ky] / d[kz], 1 / d[kz])`.
    s: Vec3,
}

impl Ray32 {
    fn new(o: Vec3, d: Vec3, t_min: f32, t_max: f32) -> Option<Ray32> {
        if !o.is_finite() || !d.is_finite() || d == Vec3::ZERO || t_min.is_nan() || t_max.is_nan() {
            return None;
        }
        let k = axes(d.abs().to_array().map(f64::from), d.to_array().map(f64::from));
        let s = Vec3::new(d[k[0]] / d[k[2]], d[k[1]] / d[k[2]], 1.0 / d[k[2]]);
        if !s.is_finite() {
            return None;
        }
        Some(Ray32 { o, inv: Vec3::new(recip32(d.x), recip32(d.y), recip32(d.z)), t_min, t_max, k, s })
    }

    fn enter(&self, n: &Node, t_max: f32) -> Option<f64> {
        let t0 = (n.lo - self.o) * self.inv;
        let t1 = (n.hi - self.o) * self.inv;
        let near = t0.min(t1);
        let far = t0.max(t1);
        let entry = near.x.max(near.y).max(near.z).max(self.t_min);
        let exit = (far.x.min(far.y).min(far.z) * ROBUST_F32).min(t_max);
        (entry <= exit).then_some(entry as f64)
    }

    /// The watertight test: `(t, u, v, front)` for a hit in `(t_min, t_max)`.
    fn triangle(&self, tri: &[Vec3; 3], t_max: f32) -> Option<(f32, f32, f32, bool)> {
        let [kx, ky, kz] = self.k;
        let a = tri[0] - self.o;
        let b = tri[1] - self.o;
        let c = tri[2] - self.o;
        let (ax, ay) = (a[kx] - self.s.x * a[kz], a[ky] - self.s.y * a[kz]);
        let (bx, by) = (b[kx] - self.s.x * b[kz], b[ky] - self.s.y * b[kz]);
        let (cx, cy) = (c[kx] - self.s.x * c[kz], c[ky] - self.s.y * c[kz]);
        let mut u = cx * by - cy * bx;
        let mut v = ax * cy - ay * cx;
        let mut w = bx * ay - by * ax;
        if u == 0.0 || v == 0.0 || w == 0.0 {
            let f = |p: f32, q: f32, r: f32, s: f32| (p as f64 * q as f64 - r as f64 * s as f64) as f32;
            u = f(cx, by, cy, bx);
            v = f(ax, cy, ay, cx);
            w = f(bx, ay, by, ax);
        }
        if (u < 0.0 || v < 0.0 || w < 0.0) && (u > 0.0 || v > 0.0 || w > 0.0) {
            return None;
        }
        let det = u + v + w;
        if det == 0.0 {
            return None;
        }
        let tt = u * (self.s.z * a[kz]) + v * (self.s.z * b[kz]) + w * (self.s.z * c[kz]);
        let t = tt / det;
        (t > self.t_min && t < t_max).then_some((t, v / det, w / det, det > 0.0))
    }
}

/// The permutation of the watertight test: `kz` the axis of the largest
/// |d| component, `kx`, `ky` the next two cyclically, swapped when `d[kz] < 0`
/// so that the winding (and the sign of the determinant) is kept.
fn axes(abs: [f64; 3], d: [f64; 3]) -> [usize; 3] {
    let kz = if abs[0] >= abs[1] && abs[0] >= abs[2] {
        0
    } else if abs[1] >= abs[2] {
        1
    } else {
        2
    };
    let (kx, ky) = ((kz + 1) % 3, (kz + 2) % 3);
    if d[kz] < 0.0 { [ky, kx, kz] } else { [kx, ky, kz] }
}

struct Closest32 {
    ray: Ray32,
    best: Option<(usize, f32, f32, f32, bool)>,
    /// Whether back-facing hits are passed through.
    front_only: bool,
}

impl Query for Closest32 {
    fn enter(&self, n: &Node) -> Option<f64> {
        self.ray.enter(n, self.ray.t_max)
    }

    fn t_max(&self) -> f64 {
        self.ray.t_max as f64
    }

    fn leaf(&mut self, tris: &[[Vec3; 3]], first: usize) -> bool {
        for (i, tri) in tris.iter().enumerate() {
            if let Some((t, u, v, front)) = self.ray.triangle(tri, self.ray.t_max)
                && (front || !self.front_only)
            {
                self.ray.t_max = t;
                self.best = Some((first + i, t, u, v, front));
            }
        }
        false
    }
}

struct Any32 {
    ray: Ray32,
    hit: bool,
}

impl Query for Any32 {
    fn enter(&self, n: &Node) -> Option<f64> {
        self.ray.enter(n, self.ray.t_max)
    }

    fn t_max(&self) -> f64 {
        self.ray.t_max as f64
    }

    fn leaf(&mut self, tris: &[[Vec3; 3]], _first: usize) -> bool {
        self.hit = tris.iter().any(|tri| self.ray.triangle(tri, self.ray.t_max).is_some());
        self.hit
    }
}

/// An f64 ray prepared for the box and triangle tests (fields as [`Ray32`]).
struct Ray64 {
    o: DVec3,
    inv: DVec3,
    t_min: f64,
    t_max: f64,
    k: [usize; 3],
    s: DVec3,
}

impl Ray64 {
    fn new(o: DVec3, d: DVec3, t_min: f64, t_max: f64) -> Option<Ray64> {
        if !o.is_finite() || !d.is_finite() || d == DVec3::ZERO || t_min.is_nan() || t_max.is_nan() {
            return None;
        }
        let k = axes(d.abs().to_array(), d.to_array());
        let s = DVec3::new(d[k[0]] / d[k[2]], d[k[1]] / d[k[2]], 1.0 / d[k[2]]);
        if !s.is_finite() {
            return None;
        }
        Some(Ray64 { o, inv: DVec3::new(recip64(d.x), recip64(d.y), recip64(d.z)), t_min, t_max, k, s })
    }

    fn enter(&self, n: &Node) -> Option<f64> {
        let t0 = (n.lo.as_dvec3() - self.o) * self.inv;
        let t1 = (n.hi.as_dvec3() - self.o) * self.inv;
        let near = t0.min(t1);
        let far = t0.max(t1);
        let entry = near.x.max(near.y).max(near.z).max(self.t_min);
        let exit = (far.x.min(far.y).min(far.z) * ROBUST_F64).min(self.t_max);
        (entry <= exit).then_some(entry)
    }

    fn triangle(&self, tri: &[Vec3; 3]) -> Option<(f64, f64, f64, bool)> {
        let [kx, ky, kz] = self.k;
        let a = tri[0].as_dvec3() - self.o;
        let b = tri[1].as_dvec3() - self.o;
        let c = tri[2].as_dvec3() - self.o;
        let (ax, ay) = (a[kx] - self.s.x * a[kz], a[ky] - self.s.y * a[kz]);
        let (bx, by) = (b[kx] - self.s.x * b[kz], b[ky] - self.s.y * b[kz]);
        let (cx, cy) = (c[kx] - self.s.x * c[kz], c[ky] - self.s.y * c[kz]);
        let u = cx * by - cy * bx;
        let v = ax * cy - ay * cx;
        let w = bx * ay - by * ax;
        if (u < 0.0 || v < 0.0 || w < 0.0) && (u > 0.0 || v > 0.0 || w > 0.0) {
            return None;
        }
        let det = u + v + w;
        if det == 0.0 {
            return None;
        }
        let tt = u * (self.s.z * a[kz]) + v * (self.s.z * b[kz]) + w * (self.s.z * c[kz]);
        let t = tt / det;
        (t > self.t_min && t < self.t_max).then_some((t, v / det, w / det, det > 0.0))
    }
}

struct Closest64 {
    ray: Ray64,
    best: Option<(usize, f64, f64, f64, bool)>,
}

impl Query for Closest64 {
    fn enter(&self, n: &Node) -> Option<f64> {
        self.ray.enter(n)
    }

    fn t_max(&self) -> f64 {
        self.ray.t_max
    }

    fn leaf(&mut self, tris: &[[Vec3; 3]], first: usize) -> bool {
        for (i, tri) in tris.iter().enumerate() {
            if let Some((t, u, v, front)) = self.ray.triangle(tri) {
                self.ray.t_max = t;
                self.best = Some((first + i, t, u, v, front));
            }
        }
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sampling::{Stream, uniform_sphere};

    fn rand_vec(rng: &mut Stream, scale: f32) -> Vec3 {
        Vec3::new(rng.next() as f32, rng.next() as f32, rng.next() as f32) * (2.0 * scale) - Vec3::splat(scale)
    }

    /// A random soup: `n` triangles of size up to `size` anywhere in [-10, 10]^3,
    /// plus a few degenerate ones (repeated vertex, collinear).
    fn soup(n: usize, size: f32, seed: u64) -> (Vec<Vec3>, Vec<[u32; 3]>) {
        let mut rng = Stream::new(seed, 0, 0);
        let mut pos = Vec::new();
        let mut tri = Vec::new();
        for _ in 0..n {
            let c = rand_vec(&mut rng, 10.0);
            let k = pos.len() as u32;
            for _ in 0..3 {
                pos.push(c + rand_vec(&mut rng, size));
            }
            tri.push([k, k + 1, k + 2]);
        }
        let k = pos.len() as u32;
        pos.extend([Vec3::ZERO, Vec3::X, Vec3::X * 2.0]);
        tri.push([k, k + 1, k + 2]); // collinear
        tri.push([k, k, k + 1]); // repeated vertex
        tri.push([k, k + 1, 99_999]); // out of range: dropped
        (pos, tri)
    }

    /// Brute force over every triangle with the same f32 test.
    fn brute(pos: &[Vec3], tris: &[[u32; 3]], o: Vec3, d: Vec3, t_max: f32) -> Option<(f32, u32)> {
        let ray = Ray32::new(o, d, 0.0, t_max)?;
        let mut best: Option<(f32, u32)> = None;
        for (n, t) in tris.iter().enumerate() {
            if t.iter().any(|&i| i as usize >= pos.len()) {
                continue;
            }
            let v = t.map(|i| pos[i as usize]);
            let lim = best.map_or(t_max, |b| b.0);
            if let Some((t, ..)) = ray.triangle(&v, lim) {
                best = Some((t, n as u32));
            }
        }
        best
    }

    #[test]
    fn agrees_with_brute_force_on_a_random_soup() {
        let (pos, tris) = soup(1000, 1.5, 3);
        let bvh = Bvh::new(&pos, &tris);
        assert_eq!(bvh.triangle_count(), 1002);
        let mut rng = Stream::new(3, 1, 0);
        let (mut hits, mut fronts) = (0, 0);
        for n in 0..4000 {
            let o = rand_vec(&mut rng, 14.0);
            let mut d = uniform_sphere(rng.next2()).as_vec3();
            if n % 10 == 0 {
                d[n % 3] = 0.0; // parallel to two axis planes
            }
            let t_max = if n % 7 == 0 { 5.0 } else { f32::INFINITY };
            let want = brute(&pos, &tris, o, d, t_max);
            let got = bvh.intersect(o, d, 0.0, t_max);
            assert_eq!(got.map(|h| (h.t, h.triangle)), want, "ray {n}");
            assert_eq!(bvh.occluded(o, d, 0.0, t_max), want.is_some(), "ray {n}");
            let g64 = bvh.intersect_f64(o.as_dvec3(), d.as_dvec3(), 0.0, t_max as f64);
            assert_eq!(g64.map(|h| h.triangle), want.map(|w| w.1), "ray {n} (f64)");
            if let (Some(h), Some(h64)) = (got, g64) {
                hits += 1;
                assert!((h.t as f64 - h64.t).abs() <= 1e-5 * h64.t.max(1.0), "{} {}", h.t, h64.t);
                assert!((h.u as f64 - h64.u).abs() < 1e-4 && (h.v as f64 - h64.v).abs() < 1e-4);
                assert_eq!(h.front, h64.front);
                // Barycentrics reproduce the point; `front` matches the geometric normal.
                let t = tris[h.triangle as usize].map(|i| pos[i as usize]);
                let p = t[0] * (1.0 - h.u - h.v) + t[1] * h.u + t[2] * h.v;
                assert!((p - (o + d * h.t)).length() < 1e-4, "{p} vs {}", o + d * h.t);
                let n = (t[1] - t[0]).cross(t[2] - t[0]);
                let cos = n.normalize().dot(d);
                if cos.abs() > 1e-3 {
                    assert_eq!(h.front, cos < 0.0, "ray {n}");
                }
                fronts += h.front as usize;
            }
        }
        // Enough of both kinds of hit for the test to mean something.
        assert!(hits > 800 && fronts > 300 && hits - fronts > 300, "{hits} hits, {fronts} front");
    }

    #[test]
    fn intersect_front_passes_through_back_faces() {
        // Two triangles facing +z at z = 0 and 1, one facing -z at z = -1.
        let pos = [
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(1.0, 0.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
            Vec3::new(0.0, 0.0, 1.0),
            Vec3::new(1.0, 0.0, 1.0),
            Vec3::new(0.0, 1.0, 1.0),
            Vec3::new(0.0, 0.0, -1.0),
            Vec3::new(0.0, 1.0, -1.0),
            Vec3::new(1.0, 0.0, -1.0),
        ];
        let bvh = Bvh::new(&pos, &[[0, 1, 2], [3, 4, 5], [6, 7, 8]]);
        let at = |z: f32| Vec3::new(0.2, 0.2, z);
        // From above, going down: the top triangle's front first, either way.
        let h = bvh.intersect_front(at(2.0), -Vec3::Z, 0.0, f32::INFINITY).unwrap();
        assert!(h.front && h.triangle == 1 && (h.t - 1.0).abs() < 1e-6, "{h:?}");
        // From between the lower two, going up: `intersect` stops at the
        // middle one's back, `intersect_front` passes through both backs and
        // misses.
        let h = bvh.intersect(at(-0.5), Vec3::Z, 0.0, f32::INFINITY).unwrap();
        assert!(!h.front && h.triangle == 0, "{h:?}");
        assert!(bvh.intersect_front(at(-0.5), Vec3::Z, 0.0, f32::INFINITY).is_none());
        // From below the -z-facing one, going up: its front.
        let h = bvh.intersect_front(at(-2.0), Vec3::Z, 0.0, f32::INFINITY).unwrap();
        assert!(h.front && h.triangle == 2 && (h.t - 1.0).abs() < 1e-6, "{h:?}");
        // From above going down, past the top one (t_min beyond it): the
        // middle one's front, not the lowest one's back further on.
        let h = bvh.intersect_front(at(2.0), -Vec3::Z, 1.5, f32::INFINITY).unwrap();
        assert!(h.front && h.triangle == 0 && (h.t - 2.0).abs() < 1e-6, "{h:?}");
    }

    #[test]
    fn empty_degenerate_and_bad_rays_hit_nothing() {
        let empty = Bvh::new(&[], &[]);
        assert!(empty.is_empty() && empty.bounds().is_none());
        assert!(empty.intersect(Vec3::ZERO, Vec3::X, 0.0, f32::INFINITY).is_none());
        assert!(!empty.occluded(Vec3::ZERO, Vec3::X, 0.0, f32::INFINITY));
        let pos = [Vec3::ZERO, Vec3::X, Vec3::Y, Vec3::new(f32::NAN, 0.0, 0.0), Vec3::X * 2.0];
        let only_bad = Bvh::new(&pos, &[[0, 1, 3], [0, 1, 4], [7, 8, 9]]);
        assert_eq!(only_bad.triangle_count(), 1); // the collinear one is kept, never hit
        assert!(only_bad.intersect(Vec3::new(0.5, 0.0, 1.0), -Vec3::Z, 0.0, f32::INFINITY).is_none());
        let one = Bvh::new(&pos, &[[0, 1, 2]]);
        let o = Vec3::new(0.2, 0.2, 1.0);
        let h = one.intersect(o, -Vec3::Z, 0.0, f32::INFINITY).unwrap();
        assert!(h.front && (h.t - 1.0).abs() < 1e-6 && (h.u - 0.2).abs() < 1e-6 && (h.v - 0.2).abs() < 1e-6);
        assert!(!one.intersect(Vec3::new(0.2, 0.2, -1.0), Vec3::Z, 0.0, f32::INFINITY).unwrap().front);
        // t range is exclusive; zero, NaN and infinite directions or origins miss.
        assert!(one.intersect(o, -Vec3::Z, 0.0, 1.0 - 1e-6).is_none());
        assert!(one.intersect(o, -Vec3::Z, 1.0 + 1e-6, 2.0).is_none());
        assert!(one.intersect(o, Vec3::ZERO, 0.0, f32::INFINITY).is_none());
        assert!(one.intersect(o, Vec3::new(0.0, f32::NAN, -1.0), 0.0, f32::INFINITY).is_none());
        assert!(one.intersect(Vec3::splat(f32::INFINITY), -Vec3::Z, 0.0, f32::INFINITY).is_none());
        assert!(one.intersect_f64(o.as_dvec3(), DVec3::ZERO, 0.0, f64::INFINITY).is_none());
        // Rays in the triangle's plane (parallel to the face) miss, also with t_max infinite.
        assert!(one.intersect(Vec3::new(-1.0, 0.2, 0.0), Vec3::X, 0.0, f32::INFINITY).is_none());
        assert!(!one.occluded(Vec3::new(-1.0, 0.2, 0.0), Vec3::X, 0.0, f32::INFINITY));
        // Many identical triangles (all centroids equal) build and hit.
        let same = Bvh::new(&pos, &vec![[0, 1, 2]; 100]);
        assert!(same.intersect(o, -Vec3::Z, 0.0, f32::INFINITY).is_some());
    }

    /// A closed unit cube `[0, 1]^3` cut into 2 n^2 triangles per face, counter-clockwise from outside.
    fn cube(n: usize) -> (Vec<Vec3>, Vec<[u32; 3]>) {
        let mut pos = Vec::new();
        let mut tri = Vec::new();
        for axis in 0..3 {
            for side in [0.0f32, 1.0] {
                let base = pos.len() as u32;
                for i in 0..=n {
                    for j in 0..=n {
                        let mut p = Vec3::ZERO;
                        p[axis] = side;
                        p[(axis + 1) % 3] = i as f32 / n as f32;
                        p[(axis + 2) % 3] = j as f32 / n as f32;
                        pos.push(p);
                    }
                }
                let at = |i: usize, j: usize| base + (i * (n + 1) + j) as u32;
                for i in 0..n {
                    for j in 0..n {
                        let (a, b, c, d) = (at(i, j), at(i + 1, j), at(i + 1, j + 1), at(i, j + 1));
                        // (e1 x e2) = +axis for this order; flip on the low side.
                        if side > 0.5 {
                            tri.push([a, b, c]);
                            tri.push([a, c, d]);
                        } else {
                            tri.push([a, c, b]);
                            tri.push([a, d, c]);
                        }
                    }
                }
            }
        }
        (pos, tri)
    }

    #[test]
    fn watertight_through_edges_and_vertices() {
        let n = 8;
        let (pos, tri) = cube(n);
        let bvh = Bvh::new(&pos, &tri);
        let c = Vec3::splat(0.5);
        // From the centre towards every grid vertex and edge midpoint of the +z and
        // -x faces: always an exit (back face) hit, never a leak.
        let mut rays = 0;
        for i in 0..=2 * n {
            for j in 0..=2 * n {
                let (x, y) = (i as f32 / (2 * n) as f32, j as f32 / (2 * n) as f32);
                for target in [Vec3::new(x, y, 1.0), Vec3::new(0.0, x, y)] {
                    for o in [c, c + Vec3::new(0.013, -0.021, 0.007)] {
                        let d = target - o;
                        let h = bvh.intersect(o, d, 0.0, f32::INFINITY).expect("leak (f32)");
                        assert!(!h.front && (h.t - 1.0).abs() < 1e-5, "{target}: {h:?}");
                        let h = bvh.intersect_f64(o.as_dvec3(), d.as_dvec3(), 0.0, f64::INFINITY).expect("leak");
                        assert!(!h.front && (h.t - 1.0).abs() < 1e-6, "{target}: {h:?}");
                        rays += 1;
                    }
                }
            }
        }
        assert_eq!(rays, 4 * (2 * n + 1) * (2 * n + 1));
        // Axis-aligned rays along the grid lines of a face, from outside: every one enters.
        for i in 0..=n {
            let x = i as f32 / n as f32;
            let o = Vec3::new(x, 0.25, 3.0);
            let h = bvh.intersect(o, -Vec3::Z, 0.0, f32::INFINITY);
            // The cube's side faces lie in the planes x = 0 and x = 1: rays in them
            // may hit those faces edge-on (no hit) or the top face; either way the
            // top (front) is the first thing met for interior grid lines.
            if i > 0 && i < n {
                let h = h.expect("leak along a grid line");
                assert!(h.front && (h.t - 2.0).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn shared_across_threads() {
        fn assert_send_sync<T: Send + Sync>() {}
        assert_send_sync::<Bvh>();
        let (pos, tri) = cube(4);
        let bvh = Bvh::new(&pos, &tri);
        let count = std::thread::scope(|s| {
            let hs: Vec<_> = (0..2)
                .map(|k| {
                    let bvh = &bvh;
                    s.spawn(move || {
                        let mut rng = Stream::new(9, k, 0);
                        (0..1000)
                            .filter(|_| {
                                let d = uniform_sphere(rng.next2()).as_vec3();
                                bvh.occluded(Vec3::splat(0.5), d, 0.0, f32::INFINITY)
                            })
                            .count()
                    })
                })
                .collect();
            hs.into_iter().map(|h| h.join().unwrap()).sum::<usize>()
        });
        assert_eq!(count, 2000);
    }
}
