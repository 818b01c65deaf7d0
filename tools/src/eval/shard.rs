//! `--shard K/N`: the part of a frame list one of N independent processes handles. Frame
//! position `i` of the list (after `--split` and `--limit`) belongs to shard `i mod N`, so
//! the N shards cover the list once and each gets every N-th frame (a long run of hard frames
//! is spread over all of them).

use crate::error::{Error, Result};
use std::fmt;
use std::str::FromStr;

/// Shard `index` of `count` (0-based: `0/1` is the whole list); always `index < count`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "ShardParts")]
pub struct Shard {
    index: usize,
    count: usize,
}

/// A shard as read from JSON, checked by [`Shard::new`].
#[derive(serde::Deserialize)]
struct ShardParts {
    index: usize,
    count: usize,
}

impl TryFrom<ShardParts> for Shard {
    type Error = Error;

    fn try_from(p: ShardParts) -> Result<Self> {
        Shard::new(p.index, p.count)
    }
}

impl Default for Shard {
    fn default() -> Self {
        Self::WHOLE
    }
}

impl Shard {
    /// The whole list (`0/1`).
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    /// Shard `index` of `count`; needs `count >= 1` and `index < count`.
    pub fn new(index: usize, count: usize) -> Result<Self> {
        if count == 0 || index >= count {
            return Err(Error::InvalidArgument(format!(
                "--shard {index}/{count}: K/N needs N >= 1 and 0 <= K < N (shards are numbered \
                 from 0: 0/{n} .. {last}/{n})",
                n = count.max(1),
                last = count.max(1) - 1
            )));
        }
        Ok(Self { index, count })
    }

    /// K of K/N.
    pub fn index(&self) -> usize {
        self.index
    }

    /// N of K/N.
    pub fn count(&self) -> usize {
        self.count
    }

    /// Whether this is the whole list.
    pub fn is_whole(&self) -> bool {
        self.count == 1
    }

    /// Whether frame position `position` is in this shard.
    pub fn contains(&self, position: usize) -> bool {
        position % self.count == self.index
    }

    /// The positions of this shard among `len` frames, in order.
    pub fn positions(&self, len: usize) -> impl Iterator<Item = usize> {
        (self.index..len).step_by(self.count)
    }

    /// The number of this shard's frames among `len`.
    pub fn len_of(&self, len: usize) -> usize {
        len.saturating_sub(self.index).div_ceil(self.count)
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl FromStr for Shard {
    type Err = Error;

    /// `K/N`, e.g. `0/4` .. `3/4`.
    fn from_str(text: &str) -> Result<Self> {
        let bad = || {
            Error::InvalidArgument(format!(
                "--shard {text:?}: expected K/N with whole numbers, 0 <= K < N (e.g. 0/4)"
            ))
        };
        let (k, n) = text.split_once('/').ok_or_else(bad)?;
        let k = k.trim().parse::<usize>().map_err(|_| bad())?;
        let n = n.trim().parse::<usize>().map_err(|_| bad())?;
        Shard::new(k, n)
    }
}

/// clap's parser of `--shard`.
pub fn parse_shard(text: &str) -> std::result::Result<Shard, String> {
    text.parse::<Shard>().map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_cover_every_position_once() -> Result<()> {
        for count in 1..=4 {
            let mut seen = vec![0usize; 10];
            for index in 0..count {
                let s = Shard::new(index, count)?;
                let mine: Vec<usize> = s.positions(10).collect();
                assert_eq!(mine.len(), s.len_of(10), "{s}");
                for p in mine {
                    assert!(s.contains(p));
                    seen[p] += 1;
                }
            }
            assert!(seen.iter().all(|&n| n == 1), "N = {count}: {seen:?}");
        }
        assert_eq!(Shard::new(4, 5)?.len_of(3), 0);
        Ok(())
    }

    #[test]
    fn a_shard_read_from_json_is_checked() -> Result<()> {
        let s = Shard::new(2, 3)?;
        let json = serde_json::to_string(&s).map_err(|e| Error::InvalidArgument(e.to_string()))?;
        assert_eq!(json, r#"{"index":2,"count":3}"#);
        let back: Shard =
            serde_json::from_str(&json).map_err(|e| Error::InvalidArgument(e.to_string()))?;
        assert_eq!(back, s);
        for bad in [r#"{"index":3,"count":3}"#, r#"{"index":0,"count":0}"#] {
            assert!(serde_json::from_str::<Shard>(bad).is_err(), "{bad}");
        }
        Ok(())
    }

    #[test]
    fn parses_k_of_n_and_refuses_the_rest() -> Result<()> {
        assert_eq!("2/3".parse::<Shard>()?, Shard::new(2, 3)?);
        assert_eq!("0/1".parse::<Shard>()?, Shard::WHOLE);
        for bad in ["3/3", "1/0", "1", "a/2", "-1/2", "1/2/3"] {
            let e = bad.parse::<Shard>().expect_err(bad);
            assert!(e.to_string().contains("--shard"), "{bad}: {e}");
        }
        Ok(())
    }
}
