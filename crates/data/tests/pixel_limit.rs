//! The pixel limit of the decoders (decompression bombs): a file whose header declares more
//! pixels than the limit is refused before it is decoded, with the file and both sizes named.
//! Its own test binary, because the limit is process-wide.

use std::path::Path;

use data::io::decode::{read_exr_depth, read_png_depth, read_rgb, set_max_pixels};

fn exr(path: &Path, w: usize, h: usize) {
    use exr::prelude::*;
    let pixels = SpecificChannels::build().with_channel("R").with_pixel_fn(|_: Vec2<usize>| (1.0f32,));
    Image::from_channels((w, h), pixels).write().to_file(path).unwrap();
}

#[test]
fn images_above_the_pixel_limit_are_refused_unread() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (20u32, 10u32);
    let depth = dir.path().join("depth.png");
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_pixel(w, h, image::Luma([1000])).save(&depth).unwrap();
    let rgb = dir.path().join("rgb.jpg");
    image::RgbImage::from_pixel(w, h, image::Rgb([10, 20, 30])).save(&rgb).unwrap();
    let exr_path = dir.path().join("depth.exr");
    exr(&exr_path, w as usize, h as usize);
    // At the default limit all three read.
    assert_eq!(read_png_depth(&depth, 1e-3).unwrap().size(), (20, 10));
    assert_eq!(read_rgb(&rgb).unwrap().size(), (20, 10));
    assert_eq!(read_exr_depth(&exr_path).unwrap().size(), (20, 10));

    set_max_pixels(199);
    for (path, e) in [
        (&depth, read_png_depth(&depth, 1e-3).err()),
        (&rgb, read_rgb(&rgb).err()),
        (&exr_path, read_exr_depth(&exr_path).err()),
    ] {
        let e = e.expect("refused").to_string();
        assert!(e.contains(path.to_str().unwrap()), "{e}");
        assert!(e.contains("20×10 = 200 pixels") && e.contains("limit of 199") && e.contains("GAA_MAX_PIXELS"), "{e}");
    }
    set_max_pixels(200);
    assert!(read_png_depth(&depth, 1e-3).is_ok(), "the limit itself is allowed");
}
