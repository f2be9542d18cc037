//! The pixel limit of the decoders (decompression bombs): a file whose header declares more
//! pixels than the limit is refused before it is decoded, with the file and both sizes named.
//! Its own test binary, because the limit is process-wide.

use std::path::Path;

use data::io::decode::{read_exr_depth, read_npy_depth, read_png_depth, read_rgb, set_max_pixels};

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

/// A PNG of a few dozen bytes whose header declares `w × h` pixels: a valid 1×1 grey PNG with
/// its IHDR size (and the chunk's CRC) rewritten.
fn png_bomb(path: &Path, w: u32, h: u32) {
    let mut bytes = Vec::new();
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_pixel(1, 1, image::Luma([1000]))
        .write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png)
        .unwrap();
    // Signature (8), IHDR length (4), "IHDR" (4), width, height, 5 more bytes, then the CRC of
    // the chunk type and data.
    assert_eq!(&bytes[12..16], b"IHDR");
    bytes[16..20].copy_from_slice(&w.to_be_bytes());
    bytes[20..24].copy_from_slice(&h.to_be_bytes());
    let crc = crc32fast::hash(&bytes[12..29]);
    bytes[29..33].copy_from_slice(&crc.to_be_bytes());
    std::fs::write(path, bytes).unwrap();
}

/// Files of a few dozen bytes whose headers claim 100,000 × 100,000 pixels are refused at the
/// default limit, by our check (the message names the sizes and the limit), before anything is
/// allocated for them.
#[test]
fn small_files_claiming_huge_images_are_refused_at_the_default_limit() {
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("bomb.png");
    png_bomb(&png, 100_000, 100_000);
    assert!(std::fs::metadata(&png).unwrap().len() < 200);
    let npy = dir.path().join("bomb.npy");
    let header = "{'descr': '<f4', 'fortran_order': False, 'shape': (100000, 100000), }";
    let pad = 64 - (10 + header.len() + 1) % 64;
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend_from_slice(&((header.len() + pad + 1) as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    bytes.extend(std::iter::repeat_n(b' ', pad));
    bytes.push(b'\n');
    bytes.extend_from_slice(&[0; 16]);
    std::fs::write(&npy, bytes).unwrap();
    for (path, e) in
        [(&png, read_png_depth(&png, 1e-3).err()), (&png, read_rgb(&png).err()), (&npy, read_npy_depth(&npy).err())]
    {
        let e = e.expect("refused").to_string();
        assert!(e.contains(path.to_str().unwrap()), "{e}");
        assert!(e.contains("100000×100000 = 10000000000 pixels") && e.contains("above the limit"), "{e}");
    }
}
