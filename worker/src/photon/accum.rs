//! Photon accumulators (docs/render-spec.md A4.1): per element and corner, fixed-point i64 with unit
//! 2⁻²⁴, so merging batches is integer addition — associative, hence bit-identical in any order
//! and under any parallel split — plus per-batch energy tallies (f64, merged in batch order).

use std::ops::AddAssign;

/// Fixed-point unit: one deposit of weight 1.0 is 2²⁴.
pub const FIXED_ONE: f64 = 16_777_216.0;

/// Luminance of linear RGB (Rec. 709, `glimpse_common::display::LUMA_F64`).
pub fn luminance(c: [f64; 3]) -> f64 {
    let w = glimpse_common::display::LUMA_F64;
    w[0] * c[0] + w[1] * c[1] + w[2] * c[2]
}

fn to_fixed(x: f64) -> i64 {
    if x.is_finite() {
        (x * FIXED_ONE).round() as i64
    } else {
        0
    }
}

/// The deposits on one element: corner sums of the dimensionless photon weight β̃ (RGB), the
/// deposit count, Σ Y(β̃) and Σ Y(β̃)².
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ElemAccum {
    pub corner: [[i64; 3]; 3],
    pub n: u32,
    pub s: i64,
    pub q: i64,
}

impl ElemAccum {
    /// Add one deposit of weight `beta` at local corner weights `w` (Σw = 1). Each channel is
    /// conserved exactly: corner 2 takes the rounding remainder.
    pub fn deposit(&mut self, beta: [f64; 3], w: [f64; 3]) {
        for (ch, &b) in beta.iter().enumerate() {
            let total = to_fixed(b);
            let c0 = to_fixed(b * w[0]);
            let c1 = to_fixed(b * w[1]);
            self.corner[0][ch] += c0;
            self.corner[1][ch] += c1;
            self.corner[2][ch] += total - c0 - c1;
        }
        let y = luminance(beta);
        self.n += 1;
        self.s += to_fixed(y);
        self.q += to_fixed(y * y);
    }

    /// Σ over corners, per channel, in fixed point.
    pub fn total_fixed(&self) -> [i64; 3] {
        let mut t = [0i64; 3];
        for c in &self.corner {
            for ch in 0..3 {
                t[ch] += c[ch];
            }
        }
        t
    }
}

impl AddAssign<&ElemAccum> for ElemAccum {
    fn add_assign(&mut self, o: &ElemAccum) {
        for c in 0..3 {
            for ch in 0..3 {
                self.corner[c][ch] += o.corner[c][ch];
            }
        }
        self.n += o.n;
        self.s += o.s;
        self.q += o.q;
    }
}

/// Energy bookkeeping in β̃ units (RGB). In expectation
/// `emitted = absorbed_expected + escaped + truncated`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Tallies {
    pub emitted: [f64; 3],
    /// β̃_in ⊙ (1 - ρ_total), added at every interaction.
    pub absorbed_expected: [f64; 3],
    pub escaped: [f64; 3],
    /// Weight left when the depth limit stopped a photon.
    pub truncated: [f64; 3],
    /// Weight arriving at the back of single-sided diffuse surfaces (not deposited).
    pub(super) backface: [f64; 3],
    pub deposited_indirect: [f64; 3],
    pub deposited_direct: [f64; 3],
    /// Deposits that fell on degenerate elements.
    pub lost: [f64; 3],
}

pub(super) fn add3(a: &mut [f64; 3], b: [f64; 3]) {
    for ch in 0..3 {
        a[ch] += b[ch];
    }
}

impl AddAssign<&Tallies> for Tallies {
    fn add_assign(&mut self, o: &Tallies) {
        add3(&mut self.emitted, o.emitted);
        add3(&mut self.absorbed_expected, o.absorbed_expected);
        add3(&mut self.escaped, o.escaped);
        add3(&mut self.truncated, o.truncated);
        add3(&mut self.backface, o.backface);
        add3(&mut self.deposited_indirect, o.deposited_indirect);
        add3(&mut self.deposited_direct, o.deposited_direct);
        add3(&mut self.lost, o.lost);
    }
}

/// The result of one photon task: one batch of one frame, sparse (hit elements only, sorted).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BatchRecord {
    pub(crate) frame: u32,
    pub batch: u32,
    /// Photons this batch stands for (N_f counts these, even when Φ_Y = 0 and none were traced).
    pub photons: u32,
    /// Total luminance flux Φ_Y(f) of the frame's emitters, W.
    pub phi_y: f64,
    /// L→(S)→…→D deposits with depth ≥ 1 (indirect lighting).
    pub indirect: Vec<(u32, ElemAccum)>,
    /// First-hit (direct) deposits; only with `deposit_direct`.
    pub direct: Vec<(u32, ElemAccum)>,
    pub tallies: Tallies,
}

/// Dense accumulators of one frame (one parity or both): the sum of its batches.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FrameAccum {
    pub(crate) frame: u32,
    /// N_f: photons summed over the merged batches.
    pub photons: u64,
    pub phi_y: f64,
    pub(crate) batches: u32,
    pub indirect: Vec<ElemAccum>,
    pub direct: Vec<ElemAccum>,
    /// Summed in the order batches were added (add them in ascending batch index).
    pub tallies: Tallies,
}

impl FrameAccum {
    pub fn new(frame: u32, n_elems: usize) -> Self {
        FrameAccum {
            frame,
            indirect: vec![ElemAccum::default(); n_elems],
            direct: vec![ElemAccum::default(); n_elems],
            ..Default::default()
        }
    }

    /// Add one batch. Integer parts are order-free; the f64 tallies are exact only when batches
    /// are added in a fixed (ascending) order.
    pub fn add_batch(&mut self, rec: &BatchRecord) {
        for (e, a) in &rec.indirect {
            self.indirect[*e as usize] += a;
        }
        for (e, a) in &rec.direct {
            self.direct[*e as usize] += a;
        }
        self.photons += rec.photons as u64;
        self.phi_y = rec.phi_y;
        self.batches += 1;
        self.tallies += &rec.tallies;
    }

    /// Merge batches given in any order: they are sorted by batch index first, so the result
    /// is bit-identical however they were produced.
    pub fn from_batches(frame: u32, n_elems: usize, records: &[&BatchRecord]) -> Self {
        let mut sorted: Vec<&BatchRecord> = records.to_vec();
        sorted.sort_by_key(|r| r.batch);
        let mut acc = FrameAccum::new(frame, n_elems);
        for r in sorted {
            acc.add_batch(r);
        }
        acc
    }

    /// Even + odd = full: add another accumulator of the same frame.
    pub fn merge(&mut self, other: &FrameAccum) {
        for (a, b) in self.indirect.iter_mut().zip(&other.indirect) {
            *a += b;
        }
        for (a, b) in self.direct.iter_mut().zip(&other.direct) {
            *a += b;
        }
        self.photons += other.photons;
        if other.batches > 0 {
            self.phi_y = other.phi_y;
        }
        self.batches += other.batches;
        self.tallies += &other.tallies;
    }
}

/// Sort a list of single deposits by element and reduce it (integer sums: order-free).
pub(super) fn reduce_sparse(mut v: Vec<(u32, ElemAccum)>) -> Vec<(u32, ElemAccum)> {
    v.sort_unstable_by_key(|(e, _)| *e);
    let mut out: Vec<(u32, ElemAccum)> = Vec::new();
    for (e, a) in v {
        match out.last_mut() {
            Some((le, la)) if *le == e => *la += &a,
            _ => out.push((e, a)),
        }
    }
    out
}

/// Magic and version of the [`BatchRecord`] byte format.
const RECORD_MAGIC: &[u8; 8] = b"GLPHOT01";

/// Why a byte string is not a batch record.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("photon batch record: {0}")]
pub struct RecordFormatError(pub(crate) String);

struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn take<const N: usize>(&mut self) -> Result<[u8; N], RecordFormatError> {
        let end = self.at.checked_add(N).filter(|&e| e <= self.b.len());
        let end = end.ok_or_else(|| RecordFormatError(format!("truncated at byte {}", self.at)))?;
        let mut out = [0u8; N];
        out.copy_from_slice(&self.b[self.at..end]);
        self.at = end;
        Ok(out)
    }
    fn u32(&mut self) -> Result<u32, RecordFormatError> {
        Ok(u32::from_le_bytes(self.take()?))
    }
    fn i64(&mut self) -> Result<i64, RecordFormatError> {
        Ok(i64::from_le_bytes(self.take()?))
    }
    fn f64(&mut self) -> Result<f64, RecordFormatError> {
        Ok(f64::from_le_bytes(self.take()?))
    }
}

impl BatchRecord {
    /// A compact, deterministic little-endian encoding (for the cache): header, tallies,
    /// then the sparse indirect and direct lists.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(128 + 96 * (self.indirect.len() + self.direct.len()));
        out.extend_from_slice(RECORD_MAGIC);
        for v in [self.frame, self.batch, self.photons] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&self.phi_y.to_le_bytes());
        let t = &self.tallies;
        for a in [
            t.emitted,
            t.absorbed_expected,
            t.escaped,
            t.truncated,
            t.backface,
            t.deposited_indirect,
            t.deposited_direct,
            t.lost,
        ] {
            for x in a {
                out.extend_from_slice(&x.to_le_bytes());
            }
        }
        for list in [&self.indirect, &self.direct] {
            out.extend_from_slice(&(list.len() as u32).to_le_bytes());
            for (e, a) in list {
                out.extend_from_slice(&e.to_le_bytes());
                for c in &a.corner {
                    for x in c {
                        out.extend_from_slice(&x.to_le_bytes());
                    }
                }
                out.extend_from_slice(&a.n.to_le_bytes());
                out.extend_from_slice(&a.s.to_le_bytes());
                out.extend_from_slice(&a.q.to_le_bytes());
            }
        }
        out
    }

    /// Decode [`Self::to_bytes`]; `n_elems` bounds the element ids (the lighting mesh size).
    pub fn from_bytes(bytes: &[u8], n_elems: usize) -> Result<BatchRecord, RecordFormatError> {
        let mut r = Reader { b: bytes, at: 0 };
        if &r.take::<8>()? != RECORD_MAGIC {
            return Err(RecordFormatError("bad magic or version".into()));
        }
        let (frame, batch, photons) = (r.u32()?, r.u32()?, r.u32()?);
        let phi_y = r.f64()?;
        let mut arrays = [[0.0f64; 3]; 8];
        for a in &mut arrays {
            for x in a.iter_mut() {
                *x = r.f64()?;
            }
        }
        let [
            emitted,
            absorbed_expected,
            escaped,
            truncated,
            backface,
            deposited_indirect,
            deposited_direct,
            lost,
        ] = arrays;
        let mut lists: [Vec<(u32, ElemAccum)>; 2] = [Vec::new(), Vec::new()];
        for list in &mut lists {
            let len = r.u32()? as usize;
            if len > n_elems {
                return Err(RecordFormatError(format!(
                    "{len} entries for {n_elems} elements"
                )));
            }
            list.reserve(len);
            for _ in 0..len {
                let e = r.u32()?;
                if e as usize >= n_elems || list.last().is_some_and(|(p, _)| *p >= e) {
                    return Err(RecordFormatError(format!(
                        "element {e} out of range or out of order"
                    )));
                }
                let mut a = ElemAccum::default();
                for c in &mut a.corner {
                    for x in c.iter_mut() {
                        *x = r.i64()?;
                    }
                }
                a.n = r.u32()?;
                a.s = r.i64()?;
                a.q = r.i64()?;
                list.push((e, a));
            }
        }
        if r.at != bytes.len() {
            return Err(RecordFormatError(format!(
                "{} trailing bytes",
                bytes.len() - r.at
            )));
        }
        let [indirect, direct] = lists;
        Ok(BatchRecord {
            frame,
            batch,
            photons,
            phi_y,
            indirect,
            direct,
            tallies: Tallies {
                emitted,
                absorbed_expected,
                escaped,
                truncated,
                backface,
                deposited_indirect,
                deposited_direct,
                lost,
            },
        })
    }
}
