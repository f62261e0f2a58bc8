//! The lighting mesh (docs/render-spec.md A3): every source triangle of the scene regularly subdivided
//! (dyadic levels) to a target element size, vertices welded within smoothing groups, vertex
//! area shares (⅓ of the adjacent element areas), and O(1) point location from a source-triangle
//! hit (barycentrics) to an element and its corner weights.
//!
//! The mesh is built once, from the rest pose. Elements are keyed by source triangle, so a moving
//! object keeps its elements in every frame; the ray caster only ever intersects source
//! triangles. An element is a fixed piece of its source triangle's barycentric subdivision, so
//! when a triangle deforms (a skin, a scale animation) each of its elements scales by the
//! triangle's own area ratio ([`LightingMesh::posed_vertex_areas`]).

use std::collections::HashMap;

use glam::DVec3;
use glimpse_common::scene::Scene;

/// How finely to subdivide (job fields under `[photons]`).
#[derive(Clone, Debug)]
pub struct MeshParams {
    /// Wanted number of elements over the whole scene; sets the edge target
    /// `h = sqrt(4·A_total / (√3·target_elements))`.
    pub target_elements: usize,
    /// Explicit edge target in metres; overrides `target_elements`.
    pub element_size: Option<f64>,
    /// Hard cap; `h` grows until the element count fits.
    pub max_elements: usize,
    /// Source edges whose face normals differ by more than this are creases (no welding).
    pub crease_angle_deg: f64,
    /// Deepest dyadic level per source triangle (4^level elements).
    pub max_level: u8,
}

impl Default for MeshParams {
    fn default() -> Self {
        MeshParams {
            target_elements: 20_000,
            element_size: None,
            max_elements: 2_000_000,
            crease_angle_deg: 30.0,
            max_level: 8,
        }
    }
}

/// Per source triangle: its subdivision level and its first element.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SrcTriInfo {
    pub level: u8,
    pub first_elem: u32,
}

/// The dense mesh photons are bucketed into.
#[derive(Clone, Debug, Default)]
pub struct LightingMesh {
    /// Vertex positions at rest (world space of the baked scene).
    pub verts: Vec<[f32; 3]>,
    /// Area-weighted element normals per vertex (unit).
    pub vert_normal: Vec<[f32; 3]>,
    /// Elements: three vertex indices, wound like their source triangle.
    pub elems: Vec<[u32; 3]>,
    /// Scene mesh index of each element (→ object id and material via the scene).
    pub elem_mesh: Vec<u32>,
    /// Element area in m² at rest; 0 marks a degenerate element (deposits on it are `lost`).
    pub elem_area: Vec<f64>,
    /// A_v = Σ_{t∋v} A_t / 3.
    pub vert_area: Vec<f64>,
    /// (element, corner) pairs per vertex, sorted; CSR with `vert_incidence_start`.
    vert_incidence: Vec<(u32, u8)>,
    vert_incidence_start: Vec<u32>,
    /// One entry per source triangle, in scene order (mesh by mesh).
    pub src_tri: Vec<SrcTriInfo>,
    /// Global index of each scene mesh's first source triangle.
    pub(super) mesh_first_tri: Vec<u32>,
    /// The edge target actually used, metres.
    pub(crate) element_size: f64,
    /// The density estimate's neighbour lists, built on first use.
    pub(crate) neighbours: super::reconstruct::NeighbourCache,
}

#[derive(Hash, PartialEq, Eq)]
enum VertKey {
    /// (mesh, canonical source vertex, smoothing component)
    Corner(u32, u32, u32),
    /// (mesh, lo vertex, hi vertex, numerator, denominator, representative triangle)
    Edge(u32, u32, u32, u32, u32, u32),
}

struct UnionFind(Vec<u32>);
impl UnionFind {
    fn find(&mut self, mut x: u32) -> u32 {
        while self.0[x as usize] != x {
            let p = self.0[x as usize];
            self.0[x as usize] = self.0[p as usize];
            x = p;
        }
        x
    }
    fn union(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            let (lo, hi) = (ra.min(rb), ra.max(rb));
            self.0[hi as usize] = lo;
        }
    }
}

/// The positions of triangle `t` of `m`, in f64; an out-of-range index or a non-finite
/// position gives a degenerate triangle at the origin (level 0, area 0: deposits are `lost`).
pub(super) fn source_triangle(m: &glimpse_common::scene::Mesh, t: &[u32; 3]) -> [DVec3; 3] {
    let p = t.map(|i| m.positions.get(i as usize).copied());
    match p {
        [Some(a), Some(b), Some(c)] if a.is_finite() && b.is_finite() && c.is_finite() => {
            [a.as_dvec3(), b.as_dvec3(), c.as_dvec3()]
        }
        _ => [DVec3::ZERO; 3],
    }
}

fn tri_area(a: DVec3, b: DVec3, c: DVec3) -> f64 {
    0.5 * (b - a).cross(c - a).length()
}

/// The scene's source triangles, in scene order: where each mesh's start, their longest
/// edges and their total area.
struct SourceTriangles {
    mesh_first_tri: Vec<u32>,
    max_edges: Vec<f64>,
    total_area: f64,
}

impl SourceTriangles {
    fn of(scene: &Scene) -> SourceTriangles {
        let mut mesh_first_tri = Vec::with_capacity(scene.meshes.len());
        let mut max_edges = Vec::new();
        let mut total_area = 0.0;
        for m in &scene.meshes {
            mesh_first_tri.push(max_edges.len() as u32);
            for tri in &m.indices {
                let p = source_triangle(m, tri);
                let e = (p[1] - p[0])
                    .length()
                    .max((p[2] - p[1]).length())
                    .max((p[0] - p[2]).length());
                max_edges.push(e);
                total_area += tri_area(p[0], p[1], p[2]);
            }
        }
        SourceTriangles {
            mesh_first_tri,
            max_edges,
            total_area,
        }
    }
}

/// The edge target `h` and each source triangle's dyadic level: `h` from the parameters,
/// grown until the element count fits `max_elements`. `diag`: the scene's bounding-box
/// diagonal (the edge target of a scene without area).
fn subdivision_levels(sources: &SourceTriangles, diag: f64, params: &MeshParams) -> (f64, Vec<u8>) {
    let total_area = sources.total_area;
    let mut h = match params.element_size {
        Some(s) if s > 0.0 && s.is_finite() => s,
        _ if total_area > 0.0 => {
            (4.0 * total_area / (3f64.sqrt() * params.target_elements.max(1) as f64)).sqrt()
        }
        _ => diag,
    };
    let level_of = |e: f64, h: f64| -> u8 {
        if e <= h || !(e / h).is_finite() {
            0
        } else {
            ((e / h).log2().ceil() as i64).clamp(0, params.max_level as i64) as u8
        }
    };
    let mut levels: Vec<u8>;
    loop {
        levels = sources.max_edges.iter().map(|&e| level_of(e, h)).collect();
        let total: u64 = levels.iter().map(|&l| 1u64 << (2 * l as u64)).sum();
        if total as usize <= params.max_elements.max(1) || levels.iter().all(|&l| l == 0) {
            break;
        }
        h *= (total as f64 / params.max_elements as f64).sqrt() * 1.0001;
    }
    (h, levels)
}

/// The lighting mesh's vertices so far, and the welded ones by key.
#[derive(Default)]
struct Welder {
    keys: HashMap<VertKey, u32>,
    positions: Vec<DVec3>,
}

impl Welder {
    /// The vertex at `pos`: the one already made for `key`, else a new one (always new
    /// without a key).
    fn vertex(&mut self, key: Option<VertKey>, pos: DVec3) -> u32 {
        let positions = &mut self.positions;
        match key {
            Some(k) => *self.keys.entry(k).or_insert_with(|| {
                positions.push(pos);
                (positions.len() - 1) as u32
            }),
            None => {
                positions.push(pos);
                (positions.len() - 1) as u32
            }
        }
    }
}

/// One scene mesh's smoothing structure: its vertices welded by exact position (canonical
/// ids), its triangles' face normals, the triangles on each edge, and the smoothing groups
/// (triangles joined across edges whose normals differ by less than the crease angle).
struct SmoothingTopology {
    canon: Vec<u32>,
    face_n: Vec<DVec3>,
    edge_tris: HashMap<(u32, u32), Vec<u32>>,
    uf: UnionFind,
    cos_crease: f64,
}

impl SmoothingTopology {
    fn of(m: &glimpse_common::scene::Mesh, cos_crease: f64) -> SmoothingTopology {
        // Canonical source vertices: weld by exact position.
        let mut canon_of_pos: HashMap<[u32; 3], u32> = HashMap::new();
        let canon: Vec<u32> = m
            .positions
            .iter()
            .map(|p| {
                let key = [p.x.to_bits(), p.y.to_bits(), p.z.to_bits()];
                let next = canon_of_pos.len() as u32;
                *canon_of_pos.entry(key).or_insert(next)
            })
            .collect();
        let ntri = m.indices.len();
        let face_n: Vec<DVec3> = m
            .indices
            .iter()
            .map(|t| {
                let p = source_triangle(m, t);
                (p[1] - p[0]).cross(p[2] - p[0]).normalize_or_zero()
            })
            .collect();
        // Edge → triangles.
        let mut edge_tris: HashMap<(u32, u32), Vec<u32>> = HashMap::new();
        for (ti, t) in m.indices.iter().enumerate() {
            for e in 0..3 {
                let cv = |k: usize| canon.get(t[k] as usize).copied().unwrap_or(u32::MAX - 1);
                let (a, b) = (cv(e), cv((e + 1) % 3));
                if a != b {
                    edge_tris
                        .entry((a.min(b), a.max(b)))
                        .or_default()
                        .push(ti as u32);
                }
            }
        }
        let mut topology = SmoothingTopology {
            canon,
            face_n,
            edge_tris,
            uf: UnionFind((0..ntri as u32).collect()),
            cos_crease,
        };
        topology.join_smooth_neighbours();
        topology
    }

    /// Union the triangles of every edge that meet smoothly, edges in key order.
    fn join_smooth_neighbours(&mut self) {
        let mut edge_list: Vec<(&(u32, u32), &Vec<u32>)> = self.edge_tris.iter().collect();
        edge_list.sort_by_key(|(k, _)| **k);
        for (_, tris) in &edge_list {
            for (x, &a) in tris.iter().enumerate() {
                for &b in &tris[x + 1..] {
                    if self.smooth(a as usize, b as usize) {
                        self.uf.union(a, b);
                    }
                }
            }
        }
    }

    /// Whether triangles `a` and `b` meet smoothly (both have a normal, within the crease
    /// angle).
    fn smooth(&self, a: usize, b: usize) -> bool {
        let (na, nb) = (self.face_n[a], self.face_n[b]);
        na != DVec3::ZERO && nb != DVec3::ZERO && na.dot(nb) >= self.cos_crease
    }

    /// Representative triangle for the edge as seen from triangle `ti`.
    fn edge_rep(&self, lo: u32, hi: u32, ti: u32) -> u32 {
        self.edge_tris
            .get(&(lo, hi))
            .map(|tris| {
                tris.iter()
                    .copied()
                    .filter(|&o| o == ti || self.smooth(o as usize, ti as usize))
                    .min()
                    .unwrap_or(ti)
            })
            .unwrap_or(ti)
    }
}

/// A source triangle being subdivided: its scene mesh (index and data), its index in the
/// mesh, its vertex indices and its dyadic level.
struct GridTriangle<'a> {
    mesh_index: u32,
    mesh: &'a glimpse_common::scene::Mesh,
    index: u32,
    vertices: &'a [u32; 3],
    level: u8,
}

/// The weld key of grid vertex (i, j) of an `n`×`n` grid on `source` (`c`: the canonical ids
/// of its corners, `comp`: its smoothing group): a corner or edge point is shared with the
/// smooth neighbours on that feature; an interior point (or one on an edge collapsed to a
/// point) has none.
fn grid_vertex_key(
    source: &GridTriangle<'_>,
    topology: &SmoothingTopology,
    (i, j, n): (u32, u32, u32),
    c: [u32; 3],
    comp: u32,
) -> Option<VertKey> {
    let mi32 = source.mesh_index;
    // Which source feature does (i, j) lie on?
    let corner = if i == 0 && j == 0 {
        Some(0)
    } else if i == n && j == 0 {
        Some(1)
    } else if i == 0 && j == n {
        Some(2)
    } else {
        None
    };
    let edge = if corner.is_some() {
        None
    } else if j == 0 {
        Some((0usize, 1usize, i))
    } else if i == 0 {
        Some((0, 2, j))
    } else if i + j == n {
        Some((1, 2, j))
    } else {
        None
    };
    if let Some(k) = corner {
        Some(VertKey::Corner(mi32, c[k], comp))
    } else if let Some((a, b, param)) = edge {
        let (ca, cb) = (c[a], c[b]);
        if ca == cb {
            None
        } else {
            let mut num = if ca < cb { param } else { n - param };
            let mut den = n;
            while num % 2 == 0 && den > 1 {
                num /= 2;
                den /= 2;
            }
            let (lo, hi) = (ca.min(cb), ca.max(cb));
            Some(VertKey::Edge(
                mi32,
                lo,
                hi,
                num,
                den,
                topology.edge_rep(lo, hi, source.index),
            ))
        }
    } else {
        None
    }
}

impl LightingMesh {
    /// Build the lighting mesh of `scene` (its rest pose).
    pub fn build(scene: &Scene, params: &MeshParams) -> LightingMesh {
        let sources = SourceTriangles::of(scene);
        let diag = scene
            .bounds()
            .map(|b| (b.max - b.min).as_dvec3().length())
            .unwrap_or(1.0)
            .max(1e-9);
        let (h, levels) = subdivision_levels(&sources, diag, params);

        let cos_crease = params.crease_angle_deg.to_radians().cos();
        let degenerate_area = 1e-12 * diag * diag;
        let mut out = LightingMesh {
            mesh_first_tri: sources.mesh_first_tri,
            element_size: h,
            ..Default::default()
        };
        let mut welder = Welder::default();
        for (mi, m) in scene.meshes.iter().enumerate() {
            let mut topology = SmoothingTopology::of(m, cos_crease);
            for (ti, t) in m.indices.iter().enumerate() {
                let level = levels[out.src_tri.len()];
                let source = GridTriangle {
                    mesh_index: mi as u32,
                    mesh: m,
                    index: ti as u32,
                    vertices: t,
                    level,
                };
                out.subdivide(&source, &mut topology, &mut welder);
            }
        }
        out.set_areas_normals_incidence(&welder.positions, degenerate_area);
        out
    }

    /// Append the elements of source triangle `source` (4^level of them, its dyadic grid),
    /// welding the grid's vertices on the triangle's corners and edges to those of its
    /// smooth neighbours.
    fn subdivide(
        &mut self,
        source: &GridTriangle<'_>,
        topology: &mut SmoothingTopology,
        welder: &mut Welder,
    ) {
        let (m, t, ti) = (source.mesh, source.vertices, source.index);
        let level = source.level;
        let n = 1u32 << level;
        let p = source_triangle(m, t);
        // Out-of-range indices map to a private canonical id (never welded).
        let c = t.map(|i| {
            topology
                .canon
                .get(i as usize)
                .copied()
                .unwrap_or(u32::MAX - 1)
        });
        let comp = topology.uf.find(ti);
        // Grid vertex ids, index (i, j) → j*(n+1)+i.
        let stride = (n + 1) as usize;
        let mut grid = vec![u32::MAX; stride * stride];
        for j in 0..=n {
            for i in 0..=(n - j) {
                let pos = p[0]
                    + (p[1] - p[0]) * (i as f64 / n as f64)
                    + (p[2] - p[0]) * (j as f64 / n as f64);
                let key = grid_vertex_key(source, topology, (i, j, n), c, comp);
                grid[j as usize * stride + i as usize] = welder.vertex(key, pos);
            }
        }
        self.src_tri.push(SrcTriInfo {
            level,
            first_elem: self.elems.len() as u32,
        });
        let g = |i: u32, j: u32| grid[j as usize * stride + i as usize];
        for j in 0..n {
            for i in 0..(n - j) {
                self.elems.push([g(i, j), g(i + 1, j), g(i, j + 1)]);
                self.elem_mesh.push(source.mesh_index);
                if i + j + 2 <= n {
                    self.elems.push([g(i + 1, j), g(i + 1, j + 1), g(i, j + 1)]);
                    self.elem_mesh.push(source.mesh_index);
                }
            }
        }
    }

    /// Vertex positions, element areas (0 below `degenerate_area`), vertex areas and normals,
    /// and the vertex → element incidence, from the welded vertex `positions`.
    fn set_areas_normals_incidence(&mut self, positions: &[DVec3], degenerate_area: f64) {
        let out = self;
        let nv = positions.len();
        out.verts = positions
            .iter()
            .map(|p| [p.x as f32, p.y as f32, p.z as f32])
            .collect();
        out.vert_area = vec![0.0; nv];
        let mut normal_sum = vec![DVec3::ZERO; nv];
        let mut count = vec![0u32; nv];
        out.elem_area = Vec::with_capacity(out.elems.len());
        for e in &out.elems {
            let p = e.map(|v| positions[v as usize]);
            let cross = (p[1] - p[0]).cross(p[2] - p[0]);
            let mut a = 0.5 * cross.length();
            if a < degenerate_area || !a.is_finite() {
                a = 0.0;
            }
            out.elem_area.push(a);
            for &v in e {
                out.vert_area[v as usize] += a / 3.0;
                normal_sum[v as usize] += cross * 0.5;
                count[v as usize] += 1;
            }
        }
        out.vert_normal = normal_sum
            .iter()
            .map(|n| {
                let n = n.normalize_or_zero();
                [n.x as f32, n.y as f32, n.z as f32]
            })
            .collect();
        out.vert_incidence_start = Vec::with_capacity(nv + 1);
        let mut acc = 0u32;
        for &c in &count {
            out.vert_incidence_start.push(acc);
            acc += c;
        }
        out.vert_incidence_start.push(acc);
        let mut fill: Vec<u32> = out.vert_incidence_start[..nv].to_vec();
        out.vert_incidence = vec![(0, 0); acc as usize];
        for (ei, e) in out.elems.iter().enumerate() {
            for (corner, &v) in e.iter().enumerate() {
                let slot = &mut fill[v as usize];
                out.vert_incidence[*slot as usize] = (ei as u32, corner as u8);
                *slot += 1;
            }
        }
    }

    pub fn vertex_count(&self) -> usize {
        self.verts.len()
    }

    /// The vertex areas A_v (m²) on `posed`, the scene at a frame's time, or `None` when every
    /// source triangle keeps its rest area (rigid motion, or a scene that does not match the
    /// mesh). Each element scales by its source triangle's posed/rest area ratio.
    pub fn posed_vertex_areas(&self, posed: &Scene) -> Option<Vec<f64>> {
        if posed.meshes.len() != self.mesh_first_tri.len()
            || posed.triangle_count() != self.src_tri.len()
        {
            return None;
        }
        let mut ratios = Vec::with_capacity(self.src_tri.len());
        let mut deformed = false;
        for m in &posed.meshes {
            for t in &m.indices {
                let info = self.src_tri[ratios.len()];
                let first = info.first_elem as usize;
                let elems = first..first + (1usize << (2 * info.level as usize));
                let rest: f64 = self.elem_area[elems].iter().sum();
                let p = source_triangle(m, t);
                let ratio = if rest > 0.0 {
                    tri_area(p[0], p[1], p[2]) / rest
                } else {
                    1.0
                };
                deformed |= (ratio - 1.0).abs() > 1e-6;
                ratios.push(ratio);
            }
        }
        if !deformed {
            return None;
        }
        let mut area = vec![0.0; self.vertex_count()];
        for (info, ratio) in self.src_tri.iter().zip(&ratios) {
            let first = info.first_elem as usize;
            for e in first..first + (1usize << (2 * info.level as usize)) {
                let a = self.elem_area[e] * ratio / 3.0;
                for &v in &self.elems[e] {
                    area[v as usize] += a;
                }
            }
        }
        Some(area)
    }

    pub fn element_count(&self) -> usize {
        self.elems.len()
    }

    /// Global source-triangle index of triangle `tri` of scene mesh `mesh`.
    pub fn global_tri(&self, mesh: usize, tri: usize) -> u32 {
        self.mesh_first_tri[mesh] + tri as u32
    }

    /// The (element, corner) pairs of vertex `v`.
    pub fn incidence(&self, v: usize) -> &[(u32, u8)] {
        let (a, b) = (
            self.vert_incidence_start[v] as usize,
            self.vert_incidence_start[v + 1] as usize,
        );
        &self.vert_incidence[a..b]
    }

    /// Point location (A3): the element containing the point with barycentrics `(b1, b2)` (the
    /// weights of the source triangle's second and third vertex) and its corner weights
    /// (non-negative, summing to 1).
    pub fn locate(&self, src_tri: u32, b1: f32, b2: f32) -> (u32, [f64; 3]) {
        let info = self.src_tri[src_tri as usize];
        let n = 1i64 << info.level;
        let nf = n as f64;
        let clamp = |b: f32| {
            if b.is_finite() {
                (b as f64).clamp(0.0, 1.0)
            } else {
                0.0
            }
        };
        let (b1, b2) = (clamp(b1), clamp(b2));
        let s = nf * b1;
        let t = nf * b2;
        let mut i = (s.floor() as i64).min(n - 1);
        let j = (t.floor() as i64).min(n - 1);
        if i + j > n - 1 {
            i = n - 1 - j;
        }
        let fs = s - i as f64;
        let ft = t - j as f64;
        // Elements of row j' start after rows 0..j': row r holds 2(n-r)-1 elements.
        let row_start = |r: i64| r * (2 * n - r);
        let base = info.first_elem as i64 + row_start(j);
        if fs + ft <= 1.0 || i + j == n - 1 {
            let mut w = [1.0 - fs - ft, fs, ft];
            if i + j == n - 1 {
                for x in &mut w {
                    *x = x.max(0.0);
                }
                let sum: f64 = w.iter().sum();
                if sum > 0.0 {
                    for x in &mut w {
                        *x /= sum;
                    }
                } else {
                    w = [1.0, 0.0, 0.0];
                }
            }
            ((base + 2 * i) as u32, w)
        } else {
            (
                (base + 2 * i + 1) as u32,
                [1.0 - ft, fs + ft - 1.0, 1.0 - fs],
            )
        }
    }
}
