//! A decoded image: one value per pixel, row-major.

/// `width × height` values of type `T`, row after row.
#[derive(Clone, Debug, PartialEq)]
pub struct Raster<T> {
    pub width: usize,
    pub height: usize,
    pub data: Vec<T>,
}

impl<T> Raster<T> {
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }
}
