pub use shaderc;
