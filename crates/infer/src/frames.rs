//! Frames from files and completions to files, as `gaa-infer` handles them (docs/design.md,
//! "From a frame to a grasp planner's point cloud"). For each frame (an RGB image and its raw
//! depth) [`complete_frame`] writes, at the frame's own resolution:
//!
//! | file | content |
//! |---|---|
//! | `<name>_depth.png` | completed depth, 16-bit, millimetres (0 = none) |
//! | `<name>_depth.exr` | completed depth, 32-bit float, metres (channel `R`, as ClearGrasp and TransCG read it) |
//! | `<name>_depth.npy` | completed depth, `[H, W]` float32 NumPy array, metres |
//! | `<name>_confidence.png` | the final head's confidence, 8-bit, 0..255 for 0..1 |
//! | `<name>.ply` | the completed depth back-projected (camera frame, metres), with the RGB colours; binary little-endian |
//! | `<name>_panel.png` | RGB \| raw \| completed \| confidence, with colour bars |
//!
//! The completion itself is [`crate::Completer`]'s. Nothing is overwritten unasked
//! ([`plan_outputs`], before the first frame is read): an output that exists already needs
//! `--overwrite`, an output that would replace an input (the raw depth, an RGB frame, the
//! intrinsics file) or another frame's output is refused outright, and a folder's previous
//! outputs are never read as frames ([`frames`]).

use std::path::{Path, PathBuf};

use data::io::atomic::write_atomic;
use data::io::decode::{
    file_error as file, read_exr_depth, read_mask, read_npy_intrinsics, read_png_depth, read_rgb, read_yaml_intrinsics,
};
use data::io::encode::{write_depth_exr, write_depth_npy, write_depth_png, write_ply};
use data::vis::panels::completion_panel;
use data::{DataError, Sample};
use geom::{BackProjected, Intrinsics};

use crate::complete::Completer;
use crate::error::InferError;

/// Where the camera intrinsics come from.
#[derive(Clone, Debug, PartialEq)]
pub enum IntrinsicsArg {
    /// `fx,fy,cx,cy` in pixels at the frame's resolution.
    Values(Intrinsics),
    /// A ClearGrasp `camera_intrinsics.yaml` (scaled to the frame), a TransCG `.npy` 3×3
    /// matrix, or a JSON object `{"fx": …, "fy": …, "cx": …, "cy": …}`.
    File(PathBuf),
}

impl std::str::FromStr for IntrinsicsArg {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let parts: Vec<&str> = s.split(',').map(str::trim).collect();
        if parts.len() == 4 {
            let v: Result<Vec<f32>, _> = parts.iter().map(|p| p.parse::<f32>()).collect();
            let v = v.map_err(|e| format!("--intrinsics `{s}`: {e}"))?;
            let k = Intrinsics::new(v[0], v[1], v[2], v[3]).map_err(|e| format!("--intrinsics `{s}`: {e}"))?;
            return Ok(Self::Values(k));
        }
        Ok(Self::File(PathBuf::from(s)))
    }
}

impl IntrinsicsArg {
    /// The intrinsics at a `width × height` frame, checked against it
    /// ([`Intrinsics::check_frame`]): a matrix of another resolution is an error, not a
    /// point cloud at the wrong scale.
    pub fn resolve(&self, width: usize, height: usize) -> Result<Intrinsics, DataError> {
        let k = self.read(width, height)?;
        k.check_frame(width, height).map_err(|e| match self {
            Self::File(p) => file(p, e),
            Self::Values(_) => DataError::config("--intrinsics", e),
        })?;
        Ok(k)
    }

    fn read(&self, width: usize, height: usize) -> Result<Intrinsics, DataError> {
        let path = match self {
            Self::Values(k) => return Ok(*k),
            Self::File(p) => p,
        };
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
        match ext.as_str() {
            "yaml" | "yml" => {
                let (k, size) = read_yaml_intrinsics(path)?;
                Ok(k.scaled(size, (width, height)))
            }
            "npy" => read_npy_intrinsics(path),
            "json" => {
                let text = std::fs::read_to_string(path).map_err(|e| file(path, e))?;
                #[derive(serde::Deserialize)]
                #[serde(deny_unknown_fields)]
                struct K {
                    fx: f32,
                    fy: f32,
                    cx: f32,
                    cy: f32,
                }
                let k: K = serde_json::from_str(&text).map_err(|e| file(path, e))?;
                Intrinsics::new(k.fx, k.fy, k.cx, k.cy).map_err(|e| file(path, e))
            }
            _ => Err(file(path, "intrinsics must be fx,fy,cx,cy or a .yaml, .npy or .json file")),
        }
    }
}

/// One frame to complete.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Output file prefix.
    pub name: String,
    pub rgb: PathBuf,
    pub depth: PathBuf,
    /// The frame's object mask (`--keep-raw-outside`): non-zero = an object whose depth the
    /// completion gives; elsewhere the sensor's valid depth is kept.
    pub mask: Option<PathBuf>,
}

fn stem(p: &Path) -> String {
    p.file_stem().map_or_else(String::new, |s| s.to_string_lossy().into_owned())
}

/// The frames of `--rgb` and `--depth`, and the files of the `--rgb` folder left out because
/// they are this tool's own outputs.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameList {
    pub frames: Vec<Frame>,
    /// Images named like the outputs of another frame of the folder (`a_depth.png`,
    /// `a_confidence.png`, `a_panel.png` beside `a.png`): a previous run's results, never
    /// read as frames.
    pub skipped: Vec<PathBuf>,
}

/// The frames of `--rgb` and `--depth`: two files, or two folders whose images are paired by
/// file stem (`rgb/0001.png` with `depth/0001.png` or `depth/0001.exr`). In a folder, images
/// named like this tool's outputs of another image there are skipped ([`FrameList::skipped`]).
pub fn frames(rgb: &Path, depth: &Path) -> Result<FrameList, DataError> {
    if !rgb.is_dir() {
        let frames = vec![Frame { name: stem(rgb), rgb: rgb.to_path_buf(), depth: depth.to_path_buf(), mask: None }];
        return Ok(FrameList { frames, skipped: Vec::new() });
    }
    if !depth.is_dir() {
        return Err(file(depth, "--rgb names a folder, so --depth must name one too"));
    }
    let mut entries: Vec<PathBuf> = std::fs::read_dir(rgb)
        .map_err(|e| file(rgb, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let ext = p.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
            matches!(ext.as_str(), "png" | "jpg" | "jpeg")
        })
        .collect();
    entries.sort();
    let stems: std::collections::HashSet<String> = entries.iter().map(|p| stem(p)).collect();
    let is_output = |name: &str| {
        IMAGE_OUTPUT_SUFFIXES.iter().any(|sfx| name.strip_suffix(sfx).is_some_and(|base| stems.contains(base)))
    };
    let (mut out, mut skipped) = (Vec::new(), Vec::new());
    for p in entries {
        let name = stem(&p);
        if is_output(&name) {
            skipped.push(p);
            continue;
        }
        let d = ["png", "exr"].iter().map(|e| depth.join(format!("{name}.{e}"))).find(|d| d.is_file());
        let d = d.ok_or_else(|| {
            file(&depth.join(format!("{name}.png")), "no depth frame (.png or .exr) for this RGB frame")
        })?;
        out.push(Frame { name, rgb: p, depth: d, mask: None });
    }
    if out.is_empty() {
        return Err(file(rgb, "no .png or .jpg frames in this folder"));
    }
    Ok(FrameList { frames: out, skipped })
}

/// Gives each frame its object mask from `masks`: a file for a single frame, or a folder whose
/// images are paired with the frames by file stem (`masks/0001.png` for `rgb/0001.jpg`).
pub fn attach_masks(frames: &mut [Frame], masks: &Path) -> Result<(), DataError> {
    if !masks.is_dir() {
        if frames.len() != 1 {
            return Err(file(masks, "the frames are a folder, so the masks must be one too"));
        }
        frames[0].mask = Some(masks.to_path_buf());
        return Ok(());
    }
    for f in frames {
        let found = ["png", "jpg", "jpeg"].iter().map(|e| masks.join(format!("{}.{e}", f.name))).find(|m| m.is_file());
        let m = found.ok_or_else(|| file(&masks.join(format!("{}.png", f.name)), "no mask for this frame"))?;
        f.mask = Some(m);
    }
    Ok(())
}

/// The stem suffixes of the image files a frame writes (`<name>_depth.png`, …).
const IMAGE_OUTPUT_SUFFIXES: [&str; 3] = ["_depth", "_confidence", "_panel"];

/// The files one frame writes under the output folder.
#[derive(Clone, Debug, PartialEq)]
pub struct OutputPaths {
    pub depth_png: PathBuf,
    pub depth_exr: PathBuf,
    pub depth_npy: PathBuf,
    pub confidence: PathBuf,
    pub ply: PathBuf,
    pub panel: PathBuf,
}

impl OutputPaths {
    pub fn new(out: &Path, name: &str) -> Self {
        Self {
            depth_png: out.join(format!("{name}_depth.png")),
            depth_exr: out.join(format!("{name}_depth.exr")),
            depth_npy: out.join(format!("{name}_depth.npy")),
            confidence: out.join(format!("{name}_confidence.png")),
            ply: out.join(format!("{name}.ply")),
            panel: out.join(format!("{name}_panel.png")),
        }
    }

    pub fn all(&self) -> [&Path; 6] {
        [&self.depth_png, &self.depth_exr, &self.depth_npy, &self.confidence, &self.ply, &self.panel]
    }
}

/// Where each frame's outputs go, checked before any frame is read:
/// - two frames that would write the same file (`a.png` and `a.jpg`) are an error;
/// - an output that is one of the inputs (a frame, or the intrinsics file: `--out` at the
///   input folder with a raw depth named `shot_depth.png`) is an error, `overwrite` or not;
/// - an output file that exists already is an error unless `overwrite`.
pub fn plan_outputs(
    frames: &[Frame],
    intrinsics: &IntrinsicsArg,
    out: &Path,
    overwrite: bool,
) -> Result<Vec<OutputPaths>, DataError> {
    let plans: Vec<OutputPaths> = frames.iter().map(|f| OutputPaths::new(out, &f.name)).collect();
    let mut writers = std::collections::HashMap::new();
    for (f, plan) in frames.iter().zip(&plans) {
        if let Some(other) = writers.insert(plan.depth_png.clone(), &f.rgb) {
            return Err(file(
                &f.rgb,
                format!(
                    "writes the same outputs as {} ({}, …): rename one of the two",
                    other.display(),
                    plan.depth_png.display()
                ),
            ));
        }
    }
    // Inputs exist, so comparing canonical paths finds an output that is an input whatever
    // the spelling (`.`, `..`, links); an output folder that does not exist holds no input.
    let canonical_out = std::fs::canonicalize(out).ok();
    let mut inputs = std::collections::HashSet::new();
    let intrinsics_file = match intrinsics {
        IntrinsicsArg::File(p) => Some(p.as_path()),
        IntrinsicsArg::Values(_) => None,
    };
    for p in frames
        .iter()
        .flat_map(|f| [Some(f.rgb.as_path()), Some(f.depth.as_path()), f.mask.as_deref()])
        .flatten()
        .chain(intrinsics_file)
    {
        if let Ok(c) = std::fs::canonicalize(p) {
            inputs.insert(c);
        }
    }
    let mut existing = Vec::new();
    for path in plans.iter().flat_map(OutputPaths::all) {
        if let (Some(dir), Some(name)) = (&canonical_out, path.file_name())
            && inputs.contains(&dir.join(name))
        {
            return Err(file(path, "is one of this run's inputs: choose another --out (inputs are never overwritten)"));
        }
        if path.exists() {
            existing.push(path);
        }
    }
    if let (Some(first), false) = (existing.first(), overwrite) {
        return Err(file(
            first,
            format!("already exists ({} of this run's outputs do): pass --overwrite to replace them", existing.len()),
        ));
    }
    Ok(plans)
}

/// Reads a frame: `depth_scale` metres per unit of a 16-bit PNG (0.001 for millimetres); EXR
/// depth is in metres.
pub fn read_frame(frame: &Frame, depth_scale: f32, intrinsics: &IntrinsicsArg) -> Result<Sample, DataError> {
    let rgb = read_rgb(&frame.rgb)?;
    let is_exr = frame.depth.extension().is_some_and(|e| e.eq_ignore_ascii_case("exr"));
    let depth = if is_exr { read_exr_depth(&frame.depth)? } else { read_png_depth(&frame.depth, depth_scale)? };
    if depth.size() != rgb.size() {
        return Err(file(
            &frame.depth,
            format!("depth is {}×{} but the RGB frame is {}×{}", depth.width, depth.height, rgb.width, rgb.height),
        ));
    }
    let (w, h) = rgb.size();
    let k = intrinsics.resolve(w, h)?;
    let n = w * h;
    let mask = match &frame.mask {
        Some(path) => {
            let m = read_mask(path)?;
            if m.size() != (w, h) {
                let sizes = format!("the mask is {}×{} but the RGB frame is {w}×{h}", m.width, m.height);
                return Err(file(path, sizes));
            }
            m.data
        }
        None => vec![false; n],
    };
    Sample::from_rgb_raster(frame.name.clone(), rgb, depth.data, vec![0.0; n], mask, k)
}

/// What was written for one frame.
#[derive(Clone, Debug)]
pub struct FrameOutput {
    pub paths: OutputPaths,
    /// Points in the PLY file.
    pub points: usize,
    /// How long the completion took (preprocessing, the network, the point cloud), without
    /// the file writes.
    pub completion: std::time::Duration,
}

/// Completes one frame and writes its files to `paths` (from [`plan_outputs`]).
pub fn complete_frame(completer: &Completer, frame: &Sample, paths: &OutputPaths) -> Result<FrameOutput, InferError> {
    let started = std::time::Instant::now();
    let done = completer.complete_sample(frame)?;
    let completion = started.elapsed();
    let (w, h) = (done.width, done.height);
    write_depth_png(&paths.depth_png, &done.depth, w, h, 0.001)?;
    write_depth_exr(&paths.depth_exr, &done.depth, w, h)?;
    write_depth_npy(&paths.depth_npy, &done.depth, w, h)?;
    let conf8: Vec<u8> = done.confidence.iter().map(|&c| (c.clamp(0.0, 1.0) * 255.0).round() as u8).collect();
    let img = image::GrayImage::from_raw(w as u32, h as u32, conf8).expect("w·h values");
    write_atomic(&paths.confidence, |wr| img.write_to(wr, image::ImageFormat::Png).map_err(std::io::Error::other))?;
    write_ply(&paths.ply, &done.cloud.points, &colours(&done.cloud, frame))?;
    completion_panel(&paths.panel, frame, &done.depth, &done.confidence)?;
    Ok(FrameOutput { paths: paths.clone(), points: done.cloud.len(), completion })
}

/// Each point's colour: `frame`'s RGB at the pixel it was back-projected from.
fn colours(cloud: &BackProjected, frame: &Sample) -> Vec<[f32; 3]> {
    cloud.pixels.iter().map(|&px| std::array::from_fn(|c| frame.rgb[px as usize * 3 + c])).collect()
}

#[cfg(test)]
mod tests {
    use burn::tensor::Device;
    use data::PreprocessConfig;
    use geom::Pose;

    use super::*;
    use crate::predict::Predictor;

    #[test]
    fn intrinsics_argument_forms() {
        let k: IntrinsicsArg = "600, 600, 319.5, 239.5".parse().unwrap();
        assert_eq!(k, IntrinsicsArg::Values(Intrinsics { fx: 600.0, fy: 600.0, cx: 319.5, cy: 239.5 }));
        assert!("600,x,1,2".parse::<IntrinsicsArg>().unwrap_err().contains("--intrinsics"));
        let dir = tempfile::tempdir().unwrap();
        let j = dir.path().join("k.json");
        std::fs::write(&j, r#"{"fx": 100, "fy": 110, "cx": 31.5, "cy": 23.5}"#).unwrap();
        let k = IntrinsicsArg::File(j.clone()).resolve(64, 48).unwrap();
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (100.0, 110.0, 31.5, 23.5));
        std::fs::write(&j, r#"{"fx": 100, "fy": 110, "cx": 31.5}"#).unwrap();
        let e = IntrinsicsArg::File(j.clone()).resolve(64, 48).unwrap_err().to_string();
        assert!(e.contains("k.json") && e.contains("cy"), "{e}");
        let e = IntrinsicsArg::File(dir.path().join("k.txt")).resolve(64, 48).unwrap_err().to_string();
        assert!(e.contains(".yaml"), "{e}");
        // Intrinsics of another resolution are refused, naming where they came from.
        std::fs::write(&j, r#"{"fx": 200, "fy": 200, "cx": 63.5, "cy": 47.5}"#).unwrap();
        let e = IntrinsicsArg::File(j.clone()).resolve(64, 48).unwrap_err().to_string();
        assert!(e.contains("k.json") && e.contains("64×48") && e.contains("128×96"), "{e}");
        let e = "200,200,63.5,47.5".parse::<IntrinsicsArg>().unwrap().resolve(64, 48).unwrap_err().to_string();
        assert!(e.contains("--intrinsics") && e.contains("64×48"), "{e}");
    }

    #[test]
    fn depth_files_round_trip_through_the_readers() {
        let dir = tempfile::tempdir().unwrap();
        let (w, h) = (5, 3);
        let depth: Vec<f32> = (0..w * h).map(|i| if i == 4 { 0.0 } else { 0.5 + i as f32 * 0.0101 }).collect();
        let png = dir.path().join("d.png");
        write_depth_png(&png, &depth, w, h, 0.001).unwrap();
        let back = read_png_depth(&png, 1e-3).unwrap();
        for (a, b) in back.data.iter().zip(&depth) {
            assert!((a - b).abs() <= 0.0005 + 1e-6, "{a} vs {b}");
        }
        let exr = dir.path().join("d.exr");
        write_depth_exr(&exr, &depth, w, h).unwrap();
        assert_eq!(read_exr_depth(&exr).unwrap().data, depth);
        // The channel the field's EXR loaders ask for by name.
        let meta = exr::meta::MetaData::read_from_file(&exr, false).unwrap();
        let names: Vec<String> = meta.headers[0].channels.list.iter().map(|c| c.name.to_string()).collect();
        assert_eq!(names, ["R"]);
        // NumPy: float32, shape [H, W], C order, the values as they are.
        let npy = dir.path().join("d.npy");
        write_depth_npy(&npy, &depth, w, h).unwrap();
        let bytes = std::fs::read(&npy).unwrap();
        let file = npyz::NpyFile::new(&bytes[..]).unwrap();
        assert_eq!(file.shape(), &[h as u64, w as u64]);
        assert_eq!(file.order(), npyz::Order::C);
        assert_eq!(file.dtype(), npyz::DType::Plain("<f4".parse().unwrap()));
        assert_eq!(file.into_vec::<f32>().unwrap(), depth);
    }

    fn touch(p: &Path) -> PathBuf {
        std::fs::write(p, b"x").unwrap();
        p.to_path_buf()
    }

    /// `--out` at the input folder, with the raw depth named `shot_depth.png`: the depth output
    /// would replace the input, which is refused even with `--overwrite`.
    #[test]
    fn an_output_that_is_an_input_is_refused_even_with_overwrite() {
        let dir = tempfile::tempdir().unwrap();
        let rgb = touch(&dir.path().join("shot.png"));
        let depth = touch(&dir.path().join("shot_depth.png"));
        let list = frames(&rgb, &depth).unwrap();
        let k = IntrinsicsArg::Values(Intrinsics { fx: 1.0, fy: 1.0, cx: 0.5, cy: 0.5 });
        // Spelled differently from the inputs (`sub/..`): compared as canonical paths.
        let sub = dir.path().join("sub");
        std::fs::create_dir(&sub).unwrap();
        for overwrite in [false, true] {
            let e = plan_outputs(&list.frames, &k, &sub.join(".."), overwrite).unwrap_err().to_string();
            assert!(e.contains("shot_depth.png") && e.contains("inputs"), "{e}");
        }
        // The intrinsics file is an input too.
        let kfile = IntrinsicsArg::File(touch(&dir.path().join("frame_panel.png")));
        let list = frames(&rgb, &depth).unwrap();
        let frame = [Frame { name: "frame".into(), ..list.frames[0].clone() }];
        let e = plan_outputs(&frame, &kfile, dir.path(), true).unwrap_err().to_string();
        assert!(e.contains("frame_panel.png"), "{e}");
        std::fs::remove_file(dir.path().join("frame_panel.png")).unwrap();
        // Elsewhere the plan stands, and names every file.
        let out = dir.path().join("out");
        let plans = plan_outputs(&list.frames, &k, &out, false).unwrap();
        assert_eq!(plans, vec![OutputPaths::new(&out, "shot")]);
        assert_eq!(plans[0].depth_npy, out.join("shot_depth.npy"));
    }

    #[test]
    fn existing_outputs_need_overwrite_and_colliding_frames_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let (rgb, depth, out) = (dir.path().join("rgb"), dir.path().join("depth"), dir.path().join("out"));
        for d in [&rgb, &depth, &out] {
            std::fs::create_dir(d).unwrap();
        }
        for n in ["a", "b"] {
            touch(&rgb.join(format!("{n}.png")));
            touch(&depth.join(format!("{n}.png")));
        }
        let k = IntrinsicsArg::Values(Intrinsics { fx: 1.0, fy: 1.0, cx: 0.5, cy: 0.5 });
        let list = frames(&rgb, &depth).unwrap();
        assert_eq!(list.frames.len(), 2);
        plan_outputs(&list.frames, &k, &out, false).unwrap();
        touch(&out.join("b.ply"));
        let e = plan_outputs(&list.frames, &k, &out, false).unwrap_err().to_string();
        assert!(e.contains("b.ply") && e.contains("--overwrite") && e.contains("1 of"), "{e}");
        assert_eq!(plan_outputs(&list.frames, &k, &out, true).unwrap().len(), 2);
        // a.png and a.jpg would write the same files.
        touch(&rgb.join("a.jpg"));
        let list = frames(&rgb, &depth).unwrap();
        let e = plan_outputs(&list.frames, &k, &out, true).unwrap_err().to_string();
        assert!(e.contains("a.jpg") && e.contains("a.png") && e.contains("rename"), "{e}");
    }

    /// Outputs written into the RGB folder by an earlier run are not frames the next time; an
    /// image whose name only looks like an output (no `x.png` beside `x_depth.png`) still is.
    #[test]
    fn a_folder_s_own_outputs_are_not_read_as_frames() {
        let dir = tempfile::tempdir().unwrap();
        let (rgb, depth) = (dir.path().join("rgb"), dir.path().join("depth"));
        std::fs::create_dir(&rgb).unwrap();
        std::fs::create_dir(&depth).unwrap();
        for n in ["a", "lone_panel"] {
            touch(&rgb.join(format!("{n}.png")));
            touch(&depth.join(format!("{n}.png")));
        }
        for sfx in ["_depth.png", "_confidence.png", "_panel.png"] {
            touch(&rgb.join(format!("a{sfx}")));
        }
        touch(&rgb.join("a.ply"));
        let list = frames(&rgb, &depth).unwrap();
        let names: Vec<&str> = list.frames.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(names, ["a", "lone_panel"]);
        assert_eq!(list.skipped.len(), 3, "{:?}", list.skipped);
    }

    /// `--keep-raw M` keeps the sensor's valid depth within M of the completion, and
    /// `--keep-raw-outside MASK` everywhere outside the objects; holes get the completion.
    #[test]
    fn keep_raw_rules_keep_the_sensors_depth_where_asked() {
        use model::image::{EncoderKind, ImageBranchConfig};
        let device = Device::flex();
        let image = ImageBranchConfig { encoder: EncoderKind::Msgchn, width: 8, pretrained: None };
        let cfg = model::GaaTsoConfig { image, point_branch: false, fusion_scales: vec![], ..Default::default() };
        let predictor = Predictor::new(cfg.init(&device), device, 64, 0);
        let (w, h) = (32, 16);
        let mut c = Completer::new(predictor, PreprocessConfig { width: w, height: h, ..Default::default() });
        let rgb = vec![0.5f32; w * h * 3];
        let raw: Vec<f32> = (0..w * h).map(|i| if i % 7 == 0 { 0.0 } else { 1.0 + (i % 5) as f32 * 0.01 }).collect();
        let k = Intrinsics { fx: 30.0, fy: 30.0, cx: 16.0, cy: 8.0 };
        // Intrinsics of another resolution (principal point outside the 32×16 frame) are refused.
        let wrong = Intrinsics { cx: 40.0, ..k };
        let Err(e) = c.complete(&rgb, &raw, w, h, wrong) else { panic!("intrinsics of another frame accepted") };
        let e = e.to_string();
        assert!(e.contains("intrinsics") && e.contains("32×16"), "{e}");
        let plain = c.complete(&rgb, &raw, w, h, k).unwrap().depth;
        c.options.keep_raw = Some(1e6);
        let kept = c.complete(&rgb, &raw, w, h, k).unwrap().depth;
        for i in 0..w * h {
            assert_eq!(kept[i], if raw[i] > 0.0 { raw[i] } else { plain[i] }, "pixel {i}");
        }
        c.options.keep_raw = None;
        c.options.keep_raw_outside_mask = true;
        let mask: Vec<bool> = (0..w * h).map(|i| i % w < w / 2).collect(); // the left half is an object
        let frame = Sample {
            id: "f".into(),
            width: w,
            height: h,
            rgb: rgb.clone(),
            raw_depth: raw.clone(),
            gt_depth: vec![0.0; w * h],
            mask: mask.clone(),
            intrinsics: k,
            pose: Pose::identity(),
        };
        let outside = c.complete_sample(&frame).unwrap().depth;
        for i in 0..w * h {
            let want = if !mask[i] && raw[i] > 0.0 { raw[i] } else { plain[i] };
            assert_eq!(outside[i], want, "pixel {i}");
        }
    }

    /// Masks pair with frames by stem; a missing one or one of another size is named.
    #[test]
    fn masks_pair_by_stem_and_must_fit_the_frame() {
        let dir = tempfile::tempdir().unwrap();
        let (rgb, depth, masks) = (dir.path().join("rgb"), dir.path().join("depth"), dir.path().join("masks"));
        for d in [&rgb, &depth, &masks] {
            std::fs::create_dir(d).unwrap();
        }
        for n in ["a", "b"] {
            image::RgbImage::new(4, 2).save(rgb.join(format!("{n}.png"))).unwrap();
            write_depth_png(&depth.join(format!("{n}.png")), &[1.0; 8], 4, 2, 0.001).unwrap();
        }
        image::GrayImage::from_raw(4, 2, vec![0, 255, 0, 0, 0, 0, 9, 0]).unwrap().save(masks.join("a.png")).unwrap();
        let mut list = frames(&rgb, &depth).unwrap().frames;
        let e = attach_masks(&mut list, &masks).unwrap_err().to_string();
        assert!(e.contains("b.png") && e.contains("no mask"), "{e}");
        image::GrayImage::new(3, 2).save(masks.join("b.png")).unwrap();
        attach_masks(&mut list, &masks).unwrap();
        let k = IntrinsicsArg::Values(Intrinsics { fx: 2.0, fy: 2.0, cx: 2.0, cy: 1.0 });
        let a = read_frame(&list[0], 0.001, &k).unwrap();
        assert_eq!(a.mask, [false, true, false, false, false, false, true, false]);
        let e = read_frame(&list[1], 0.001, &k).unwrap_err().to_string();
        assert!(e.contains("b.png") && e.contains("3×2"), "{e}");
        // A mask is an input: no output may replace it, even with --overwrite.
        let f = Frame { name: "m".into(), mask: Some(touch(&dir.path().join("m_panel.png"))), ..list[0].clone() };
        let e = plan_outputs(&[f], &k, dir.path(), true).unwrap_err().to_string();
        assert!(e.contains("m_panel.png") && e.contains("inputs"), "{e}");
    }

    /// The PLY as open3d and PCL read it: parsed back by its own header (binary little-endian,
    /// float x y z, uchar red green blue), every point equals the back-projection and its colour.
    #[test]
    fn the_ply_parses_back_by_its_header() {
        let dir = tempfile::tempdir().unwrap();
        let (w, h) = (4, 2);
        let mut depth = vec![1.0f32; w * h];
        depth[3] = 0.0;
        depth[5] = f32::NAN;
        let rgb: Vec<f32> = (0..w * h * 3).map(|i| i as f32 / 23.0).collect();
        let k = Intrinsics { fx: 2.0, fy: 2.0, cx: 1.5, cy: 0.5 };
        let s = Sample::from_rgb_raster(
            "f".into(),
            data::io::decode::Raster { width: w, height: h, data: rgb.chunks(3).map(|c| [c[0], c[1], c[2]]).collect() },
            depth.clone(),
            vec![0.0; w * h],
            vec![false; w * h],
            k,
        )
        .unwrap();
        let cloud = geom::back_project_depth(&depth, w, h, &k, None).unwrap();
        assert_eq!(cloud.len(), 6);
        let p = dir.path().join("c.ply");
        write_ply(&p, &cloud.points, &colours(&cloud, &s)).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let end = bytes.windows(11).position(|x| x == b"end_header\n").unwrap() + 11;
        let header = String::from_utf8(bytes[..end].to_vec()).unwrap();
        let mut lines = header.lines();
        assert_eq!(lines.next(), Some("ply"));
        assert_eq!(lines.next(), Some("format binary_little_endian 1.0"));
        let (mut count, mut props) = (0usize, Vec::new());
        for l in lines {
            let f: Vec<&str> = l.split_whitespace().collect();
            match f[..] {
                ["element", "vertex", n] => count = n.parse().unwrap(),
                ["property", ty, name] => props.push((ty, name)),
                _ => {}
            }
        }
        assert_eq!(count, 6);
        let want =
            [("float", "x"), ("float", "y"), ("float", "z"), ("uchar", "red"), ("uchar", "green"), ("uchar", "blue")];
        assert_eq!(props, want);
        let body = &bytes[end..];
        assert_eq!(body.len(), count * (3 * 4 + 3));
        for (i, rec) in body.chunks(15).enumerate() {
            let xyz: [f32; 3] = std::array::from_fn(|c| f32::from_le_bytes(rec[4 * c..4 * c + 4].try_into().unwrap()));
            assert_eq!(xyz, cloud.points[i]);
            let px = cloud.pixels[i] as usize;
            let colour: [u8; 3] = std::array::from_fn(|c| (s.rgb[px * 3 + c] * 255.0).round() as u8);
            assert_eq!(&rec[12..], &colour);
        }
        assert_eq!(cloud.points[0][0], (0.0 - 1.5) / 2.0, "x = (u − cx)·z / fx");
    }
}
