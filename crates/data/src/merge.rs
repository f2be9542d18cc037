//! Several datasets read as one (the paper trains on ClearGrasp synthetic + OOD together).

use crate::error::DataError;
use crate::sample::Sample;
use crate::source::SampleSource;

/// The samples of every part, in order: part 0's, then part 1's, …
pub struct Merged {
    parts: Vec<Box<dyn SampleSource>>,
    /// `starts[i]` = index of part i's first sample; one extra entry = total.
    starts: Vec<usize>,
}

impl Merged {
    pub fn new(parts: Vec<Box<dyn SampleSource>>) -> Self {
        let mut starts = vec![0];
        for p in &parts {
            starts.push(starts.last().unwrap() + p.len());
        }
        Self { parts, starts }
    }

    /// (part, index within the part) of a merged index.
    fn locate(&self, index: usize) -> (usize, usize) {
        assert!(index < self.len(), "index {index} out of range for {} samples", self.len());
        let part = self.starts.partition_point(|&s| s <= index) - 1;
        (part, index - self.starts[part])
    }
}

impl SampleSource for Merged {
    fn name(&self) -> String {
        self.parts.iter().map(|p| p.name()).collect::<Vec<_>>().join(" + ")
    }

    fn len(&self) -> usize {
        *self.starts.last().unwrap()
    }

    fn id(&self, index: usize) -> String {
        let (p, i) = self.locate(index);
        self.parts[p].id(i)
    }

    fn load(&self, index: usize) -> Result<Sample, DataError> {
        let (p, i) = self.locate(index);
        self.parts[p].load(i)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synthetic::{SceneConfig, SyntheticScenes};

    #[test]
    fn indices_run_through_the_parts_in_order() {
        let cfg = SceneConfig { width: 16, height: 12, ..Default::default() };
        let a = SyntheticScenes::new(cfg.clone(), 2, 1);
        let b = SyntheticScenes::new(cfg, 3, 2);
        let (a0, b2) = (a.id(0), b.id(2));
        let m = Merged::new(vec![Box::new(a), Box::new(b)]);
        assert_eq!(m.len(), 5);
        assert_eq!(m.id(0), a0);
        assert_eq!(m.id(4), b2);
        assert_eq!(m.locate(2), (1, 0));
        assert!(m.name().contains(" + "));
        assert_eq!(m.load(4).unwrap().id, b2);
    }
}
