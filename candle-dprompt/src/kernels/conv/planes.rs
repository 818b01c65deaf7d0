//! The input of one sample as channel planes that may live in several buffers and be larger
//! than the conv's `h x w`: a channel concatenation of maps cropped at the bottom/right (the
//! prompt decoder's `_concat`), read in place instead of copied into a new tensor.

/// `channels` planes of `ph x pw` floats, contiguous; the conv reads their top-left `h x w`.
#[derive(Clone, Copy)]
pub(crate) struct Part<'a> {
    pub data: &'a [f32],
    pub channels: usize,
    pub ph: usize,
    pub pw: usize,
}

/// The channel concatenation of [`Part`]s, each cropped to `h x w`.
pub(crate) struct Planes<'a> {
    parts: Vec<Part<'a>>,
    pub c: usize,
    pub h: usize,
    pub w: usize,
}

impl<'a> Planes<'a> {
    /// A contiguous (c, h, w) input.
    pub fn contiguous(x: &'a [f32], (c, h, w): (usize, usize, usize)) -> Self {
        Self::new(
            vec![Part {
                data: x,
                channels: c,
                ph: h,
                pw: w,
            }],
            h,
            w,
        )
    }

    /// The parts' concatenation cropped to `h x w`. Panics if a part is smaller than that or
    /// shorter than its planes (callers check the shapes first).
    pub fn new(parts: Vec<Part<'a>>, h: usize, w: usize) -> Self {
        for p in &parts {
            assert!(
                p.ph >= h && p.pw >= w && p.data.len() >= p.channels * p.ph * p.pw,
                "fast conv: input part smaller than the conv's input"
            );
        }
        let c = parts.iter().map(|p| p.channels).sum();
        Self { parts, c, h, w }
    }

    /// Channel `ci`'s plane from its first row, and its row stride.
    #[inline]
    pub fn plane(&self, mut ci: usize) -> (&'a [f32], usize) {
        for p in &self.parts {
            if ci < p.channels {
                let n = p.ph * p.pw;
                return (&p.data[ci * n..(ci + 1) * n], p.pw);
            }
            ci -= p.channels;
        }
        panic!("fast conv: channel out of range")
    }
}
