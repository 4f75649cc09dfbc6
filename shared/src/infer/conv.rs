//! 2-D convolutions and transposed convolutions as `gemm` products (im2col / col2im), for the
//! conv (TileWorld) encoder and decoder of the fast inference.
//!
//! Activations between layers are kept channels-last (`[N, H, W, C]`, "HWC") so that every
//! patch row copies contiguous channel runs; the observation itself is channels-first (`CHW`, the
//! environment's layout), so the first convolution reads CHW and the last transposed convolution
//! writes CHW.
//!
//! Semantics match burn's (and PyTorch's) `Conv2d` and `ConvTranspose2d` with groups 1 and
//! dilation 1:
//! - conv: `y[co, oy, ox] = b[co] + sum_{ci, ky, kx} x[ci, oy*s - p + ky, ox*s - p + kx] W[co, ci, ky, kx]`;
//! - transposed: `y[co, iy*s - p + ky, ix*s - p + kx] += x[ci, iy, ix] W[ci, co, ky, kx]`, plus `b[co]`,
//!   output side `(H - 1) s - 2p + k + p_out`.

use super::kernels::{Threads, matmul};

/// Memory layout of an image batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// `[N, C, H, W]`.
    Chw,
    /// `[N, H, W, C]`.
    Hwc,
}

/// Geometry of one layer: input `c_in x h_in x w_in`, output `c_out x h_out x w_out`, square
/// kernel `k`, stride `s`, padding `p` (symmetric).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Geom {
    /// Input channels.
    pub c_in: usize,
    /// Output channels.
    pub c_out: usize,
    /// Input height.
    pub h_in: usize,
    /// Input width.
    pub w_in: usize,
    /// Output height.
    pub h_out: usize,
    /// Output width.
    pub w_out: usize,
    /// Kernel height.
    pub kh: usize,
    /// Kernel width.
    pub kw: usize,
    /// Stride (rows, columns).
    pub stride: [usize; 2],
    /// Padding (rows, columns).
    pub pad: [usize; 2],
}

impl Geom {
    /// Values of one input image.
    pub fn in_len(&self) -> usize {
        self.c_in * self.h_in * self.w_in
    }

    /// Values of one output image.
    pub fn out_len(&self) -> usize {
        self.c_out * self.h_out * self.w_out
    }
}

/// A convolution packed for im2col: `w: [kh*kw*c_in, c_out]` with rows in `(ky, kx, ci)` order.
#[derive(Debug, Clone)]
pub struct Conv {
    /// Geometry.
    pub g: Geom,
    w: Vec<f32>,
    b: Vec<f32>,
}

impl Conv {
    /// From burn's `Conv2d` weight `[c_out, c_in, kh, kw]` (row-major values) and bias.
    pub fn new(g: Geom, weight: &[f32], bias: Option<&[f32]>) -> Option<Self> {
        let (ci, co, kh, kw) = (g.c_in, g.c_out, g.kh, g.kw);
        if weight.len() != co * ci * kh * kw || bias.is_some_and(|b| b.len() != co) {
            return None;
        }
        let mut w = vec![0.0; kh * kw * ci * co];
        for o in 0..co {
            for i in 0..ci {
                for y in 0..kh {
                    for x in 0..kw {
                        w[((y * kw + x) * ci + i) * co + o] =
                            weight[((o * ci + i) * kh + y) * kw + x];
                    }
                }
            }
        }
        Some(Self {
            g,
            w,
            b: bias.map_or_else(|| vec![0.0; co], <[f32]>::to_vec),
        })
    }

    /// Rows of the patch matrix for `n` images.
    pub fn cols_len(&self, n: usize) -> usize {
        n * self.g.h_out * self.g.w_out * self.g.kh * self.g.kw * self.g.c_in
    }

    /// `x: [n, in]` in layout `input` -> `y: [n, h_out, w_out, c_out]` (HWC), using `cols`
    /// (at least [`Conv::cols_len`] values) for the patch matrix `[n*h_out*w_out, kh*kw*c_in]`.
    pub fn forward(
        &self,
        t: Threads,
        n: usize,
        x: &[f32],
        input: Layout,
        cols: &mut [f32],
        y: &mut [f32],
    ) {
        let g = &self.g;
        let p = g.kh * g.kw * g.c_in;
        let rows = n * g.h_out * g.w_out;
        let in_len = g.in_len();
        for img in 0..n {
            let xi = &x[img * in_len..(img + 1) * in_len];
            for oy in 0..g.h_out {
                for ox in 0..g.w_out {
                    let r = (img * g.h_out + oy) * g.w_out + ox;
                    let row = &mut cols[r * p..(r + 1) * p];
                    for ky in 0..g.kh {
                        let iy = (oy * g.stride[0] + ky).wrapping_sub(g.pad[0]);
                        for kx in 0..g.kw {
                            let ix = (ox * g.stride[1] + kx).wrapping_sub(g.pad[1]);
                            let dst =
                                &mut row[(ky * g.kw + kx) * g.c_in..(ky * g.kw + kx + 1) * g.c_in];
                            if iy >= g.h_in || ix >= g.w_in {
                                dst.fill(0.0);
                                continue;
                            }
                            match input {
                                Layout::Hwc => {
                                    let at = (iy * g.w_in + ix) * g.c_in;
                                    dst.copy_from_slice(&xi[at..at + g.c_in]);
                                }
                                Layout::Chw => {
                                    for (ci, d) in dst.iter_mut().enumerate() {
                                        *d = xi[(ci * g.h_in + iy) * g.w_in + ix];
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
        super::kernels::fill_rows(y, g.c_out, rows, &self.b);
        matmul(
            t, rows, g.c_out, p, y, g.c_out, true, cols, p, &self.w, g.c_out,
        );
    }
}

/// A transposed convolution packed for col2im: `w: [c_in, kh*kw*c_out]` with columns in
/// `(ky, kx, co)` order.
#[derive(Debug, Clone)]
pub struct ConvT {
    /// Geometry.
    pub g: Geom,
    w: Vec<f32>,
    b: Vec<f32>,
}

impl ConvT {
    /// From burn's `ConvTranspose2d` weight `[c_in, c_out, kh, kw]` and bias.
    pub fn new(g: Geom, weight: &[f32], bias: Option<&[f32]>) -> Option<Self> {
        let (ci, co, kh, kw) = (g.c_in, g.c_out, g.kh, g.kw);
        if weight.len() != co * ci * kh * kw || bias.is_some_and(|b| b.len() != co) {
            return None;
        }
        let wide = kh * kw * co;
        let mut w = vec![0.0; ci * wide];
        for i in 0..ci {
            for o in 0..co {
                for y in 0..kh {
                    for x in 0..kw {
                        w[i * wide + (y * kw + x) * co + o] =
                            weight[((i * co + o) * kh + y) * kw + x];
                    }
                }
            }
        }
        Some(Self {
            g,
            w,
            b: bias.map_or_else(|| vec![0.0; co], <[f32]>::to_vec),
        })
    }

    /// Values of the column matrix for `n` images.
    pub fn cols_len(&self, n: usize) -> usize {
        n * self.g.h_in * self.g.w_in * self.g.kh * self.g.kw * self.g.c_out
    }

    /// `x: [n, h_in, w_in, c_in]` (HWC) -> `y: [n, out]` in layout `output`, using `cols` (at
    /// least [`ConvT::cols_len`] values) for `[n*h_in*w_in, kh*kw*c_out]`.
    pub fn forward(
        &self,
        t: Threads,
        n: usize,
        x: &[f32],
        cols: &mut [f32],
        output: Layout,
        y: &mut [f32],
    ) {
        let g = &self.g;
        let wide = g.kh * g.kw * g.c_out;
        // cols[(img, iy, ix), (ky, kx, co)] = sum_ci x[img, iy, ix, ci] W[ci, co, ky, kx].
        let rows = n * g.h_in * g.w_in;
        matmul(
            t, rows, wide, g.c_in, cols, wide, false, x, g.c_in, &self.w, wide,
        );
        let out_len = g.out_len();
        let plane = g.h_out * g.w_out;
        for img in 0..n {
            let yi = &mut y[img * out_len..(img + 1) * out_len];
            match output {
                Layout::Hwc => super::kernels::fill_rows(yi, g.c_out, plane, &self.b),
                Layout::Chw => {
                    for (co, b) in self.b.iter().enumerate() {
                        yi[co * plane..(co + 1) * plane].fill(*b);
                    }
                }
            }
            for iy in 0..g.h_in {
                for ix in 0..g.w_in {
                    let r = (img * g.h_in + iy) * g.w_in + ix;
                    let cr = &cols[r * wide..(r + 1) * wide];
                    for ky in 0..g.kh {
                        let oy = (iy * g.stride[0] + ky).wrapping_sub(g.pad[0]);
                        if oy >= g.h_out {
                            continue;
                        }
                        for kx in 0..g.kw {
                            let ox = (ix * g.stride[1] + kx).wrapping_sub(g.pad[1]);
                            if ox >= g.w_out {
                                continue;
                            }
                            let src =
                                &cr[(ky * g.kw + kx) * g.c_out..(ky * g.kw + kx + 1) * g.c_out];
                            match output {
                                Layout::Hwc => {
                                    let at = (oy * g.w_out + ox) * g.c_out;
                                    for (d, s) in yi[at..at + g.c_out].iter_mut().zip(src) {
                                        *d += s;
                                    }
                                }
                                Layout::Chw => {
                                    for (co, s) in src.iter().enumerate() {
                                        yi[co * plane + oy * g.w_out + ox] += s;
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn geom(c_in: usize, c_out: usize, h: usize, transposed: bool) -> Geom {
        let out = if transposed { 2 * h } else { h / 2 };
        Geom {
            c_in,
            c_out,
            h_in: h,
            w_in: h,
            h_out: out,
            w_out: out,
            kh: 4,
            kw: 4,
            stride: [2, 2],
            pad: [1, 1],
        }
    }

    fn vals(n: usize, seed: f32) -> Vec<f32> {
        (0..n).map(|i| ((i as f32 + seed) * 0.61).sin()).collect()
    }

    #[test]
    fn conv_matches_the_definition() {
        let g = geom(3, 5, 8, false);
        let w = vals(5 * 3 * 16, 0.5);
        let b = vals(5, 2.0);
        let conv = Conv::new(g, &w, Some(&b)).unwrap();
        let n = 2;
        let x = vals(n * g.in_len(), 1.0); // CHW
        let mut cols = vec![0.0; conv.cols_len(n)];
        let mut y = vec![0.0; n * g.out_len()];
        conv.forward(Threads::One, n, &x, Layout::Chw, &mut cols, &mut y);
        for img in 0..n {
            for co in 0..5 {
                for oy in 0..4 {
                    for ox in 0..4 {
                        let mut want = b[co];
                        for ci in 0..3 {
                            for ky in 0..4 {
                                for kx in 0..4 {
                                    let iy = (oy * 2 + ky) as isize - 1;
                                    let ix = (ox * 2 + kx) as isize - 1;
                                    if (0..8).contains(&iy) && (0..8).contains(&ix) {
                                        let xv =
                                            x[img * 192 + (ci * 8 + iy as usize) * 8 + ix as usize];
                                        want += xv * w[((co * 3 + ci) * 4 + ky) * 4 + kx];
                                    }
                                }
                            }
                        }
                        let got = y[img * 80 + (oy * 4 + ox) * 5 + co]; // HWC
                        assert!(
                            (got - want).abs() < 1e-4,
                            "{img} {co} {oy} {ox}: {got} vs {want}"
                        );
                    }
                }
            }
        }
        // The same input in HWC gives the same output.
        let mut xh = vec![0.0; x.len()];
        for img in 0..n {
            for ci in 0..3 {
                for p in 0..64 {
                    xh[img * 192 + p * 3 + ci] = x[img * 192 + ci * 64 + p];
                }
            }
        }
        let mut y2 = vec![0.0; y.len()];
        conv.forward(Threads::One, n, &xh, Layout::Hwc, &mut cols, &mut y2);
        assert_eq!(y, y2);
    }

    #[test]
    fn transposed_conv_matches_the_definition() {
        let g = geom(4, 3, 3, true);
        let w = vals(4 * 3 * 16, 0.25);
        let b = vals(3, 7.0);
        let ct = ConvT::new(g, &w, Some(&b)).unwrap();
        let n = 2;
        let x = vals(n * g.in_len(), 3.0); // HWC
        let mut cols = vec![0.0; ct.cols_len(n)];
        let mut y = vec![0.0; n * g.out_len()];
        ct.forward(Threads::One, n, &x, &mut cols, Layout::Chw, &mut y);
        let mut want = vec![0.0f32; n * g.out_len()];
        for img in 0..n {
            for co in 0..3 {
                for p in 0..36 {
                    want[img * 108 + co * 36 + p] = b[co];
                }
            }
            for iy in 0..3 {
                for ix in 0..3 {
                    for ci in 0..4 {
                        let xv = x[img * 36 + (iy * 3 + ix) * 4 + ci];
                        for co in 0..3 {
                            for ky in 0..4 {
                                for kx in 0..4 {
                                    let oy = (iy * 2 + ky) as isize - 1;
                                    let ox = (ix * 2 + kx) as isize - 1;
                                    if (0..6).contains(&oy) && (0..6).contains(&ox) {
                                        want[img * 108
                                            + co * 36
                                            + oy as usize * 6
                                            + ox as usize] +=
                                            xv * w[((ci * 3 + co) * 4 + ky) * 4 + kx];
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
        for (a, b) in y.iter().zip(&want) {
            assert!((a - b).abs() < 1e-4);
        }
        let mut yh = vec![0.0; y.len()];
        ct.forward(Threads::One, n, &x, &mut cols, Layout::Hwc, &mut yh);
        for img in 0..n {
            for co in 0..3 {
                for p in 0..36 {
                    assert!((yh[img * 108 + p * 3 + co] - y[img * 108 + co * 36 + p]).abs() < 1e-6);
                }
            }
        }
    }
}
