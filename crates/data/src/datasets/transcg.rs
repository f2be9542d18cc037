//! TransCG (docs/datasets.md, "TransCG"): a root `metadata.json` with the `train` and `test` scene lists,
//! a `metadata.json` per scene with each camera's valid perspectives, and per perspective
//! `rgb{c}.png`, `depth{c}.png`, `depth{c}-gt.png`, `depth{c}-gt-mask.png` for camera c = 1
//! (RealSense D435, depth in mm) and c = 2 (RealSense L515, depth in 1/4000 m); intrinsics in
//! `camera_intrinsics/{1-camIntrinsics-D435,2-camIntrinsics-L515}.npy`. One sample is one
//! (scene, perspective, camera), as in the reference loader.

use std::path::{Path, PathBuf};

use geom::Intrinsics;
use serde::{Deserialize, Serialize};

use crate::error::DataError;
use crate::io::decode::{read_mask, read_npy_intrinsics, read_png_depth, read_rgb};
use crate::sample::Sample;
use crate::source::{SampleSource, no_samples, read_json, read_sized, require};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TrainTest {
    Train,
    Test,
}

/// The two TransCG cameras.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum TransCgCamera {
    /// Camera 1, RealSense D435.
    #[serde(rename = "d435")]
    D435,
    /// Camera 2, RealSense L515.
    #[serde(rename = "l515")]
    L515,
}

impl TransCgCamera {
    pub const ALL: [Self; 2] = [Self::D435, Self::L515];

    /// The digit in the file names.
    pub fn number(self) -> u8 {
        match self {
            Self::D435 => 1,
            Self::L515 => 2,
        }
    }

    /// Depth PNG units: D435 millimetres, L515 1/4000 m (TransCG `process_depth`).
    pub fn metres_per_unit(self) -> f32 {
        match self {
            Self::D435 => 1e-3,
            Self::L515 => 2.5e-4,
        }
    }

    pub fn intrinsics_file(self) -> &'static str {
        match self {
            Self::D435 => "1-camIntrinsics-D435.npy",
            Self::L515 => "2-camIntrinsics-L515.npy",
        }
    }

    fn name(self) -> &'static str {
        match self {
            Self::D435 => "d435",
            Self::L515 => "l515",
        }
    }
}

/// Root `metadata.json` (the keys this reader needs; others are ignored).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RootMetadata {
    pub train: Vec<u32>,
    pub test: Vec<u32>,
}

/// `scene{N}/metadata.json` (the keys this reader needs; others are ignored).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SceneMetadata {
    /// `cluttered` or `isolated`.
    #[serde(rename = "type")]
    pub kind: String,
    #[serde(rename = "D435_valid_perspective_list")]
    pub d435_valid: Vec<u32>,
    #[serde(rename = "L515_valid_perspective_list")]
    pub l515_valid: Vec<u32>,
}

struct Item {
    scene: u32,
    perspective: u32,
    camera: TransCgCamera,
}

pub struct TransCg {
    root: PathBuf,
    split: TrainTest,
    intrinsics: Vec<(TransCgCamera, Intrinsics)>,
    items: Vec<Item>,
}

impl TransCg {
    /// Lists the split's scenes (every camera in `cameras`) from the metadata files.
    pub fn open(root: &Path, split: TrainTest, cameras: &[TransCgCamera]) -> Result<Self, DataError> {
        let meta_path = root.join("metadata.json");
        require(&meta_path, "TransCG root metadata.json")?;
        let meta: RootMetadata = read_json(&meta_path)?;
        let mut intrinsics = Vec::new();
        for &cam in cameras {
            let p = root.join("camera_intrinsics").join(cam.intrinsics_file());
            require(&p, "camera intrinsics")?;
            intrinsics.push((cam, read_npy_intrinsics(&p)?));
        }
        let scenes = match split {
            TrainTest::Train => &meta.train,
            TrainTest::Test => &meta.test,
        };
        let mut items = Vec::new();
        for &scene in scenes {
            let p = root.join(format!("scene{scene}")).join("metadata.json");
            require(&p, "scene metadata.json")?;
            let sm: SceneMetadata = read_json(&p)?;
            for &camera in cameras {
                let list = match camera {
                    TransCgCamera::D435 => &sm.d435_valid,
                    TransCgCamera::L515 => &sm.l515_valid,
                };
                items.extend(list.iter().map(|&perspective| Item { scene, perspective, camera }));
            }
        }
        if items.is_empty() {
            return Err(no_samples(root, "no valid perspective in the split's scenes"));
        }
        Ok(Self { root: root.to_path_buf(), split, intrinsics, items })
    }
}

impl SampleSource for TransCg {
    fn name(&self) -> String {
        format!("transcg/{}", if self.split == TrainTest::Train { "train" } else { "test" })
    }

    fn len(&self) -> usize {
        self.items.len()
    }

    fn id(&self, index: usize) -> String {
        let it = &self.items[index];
        format!("transcg/scene{}/{}/{}", it.scene, it.perspective, it.camera.name())
    }

    fn load(&self, index: usize) -> Result<Sample, DataError> {
        let it = &self.items[index];
        let dir = self.root.join(format!("scene{}", it.scene)).join(it.perspective.to_string());
        let c = it.camera.number();
        let rgb = read_rgb(&dir.join(format!("rgb{c}.png")))?;
        let size = rgb.size();
        let unit = it.camera.metres_per_unit();
        let depth = |name: String| read_sized(&dir.join(name), "depth file", size, |p| read_png_depth(p, unit));
        let raw_depth = depth(format!("depth{c}.png"))?;
        let gt_depth = depth(format!("depth{c}-gt.png"))?;
        let mask = read_sized(&dir.join(format!("depth{c}-gt-mask.png")), "object mask", size, read_mask)?;
        let intrinsics =
            self.intrinsics.iter().find(|(k, _)| *k == it.camera).expect("listed cameras have intrinsics").1;
        Sample::from_rgb_raster(self.id(index), rgb, raw_depth, gt_depth, mask, intrinsics)
    }
}
