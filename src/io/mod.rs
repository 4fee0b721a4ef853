//! Host file I/O shared by every module: atomic writes and the cache folder (`fs`), the one host
//! image type with its PNG/EXR codecs and the sRGB transfer functions (`image`), and the
//! cameras.json views file (`views`).

pub mod fs;
pub mod image;
pub mod views;

pub use fs::{cache_dir, write_atomic, write_file};
pub use image::Image;
pub use views::ViewsFile;
