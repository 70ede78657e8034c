//! A plain RGB colour and the palette figures use.

use plotters::style::RGBColor;

/// An 8-bit RGB colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Rgb(pub u8, pub u8, pub u8);

impl Rgb {
    /// Red, e.g. the border of a frame inside an error segment.
    pub const RED: Rgb = Rgb(214, 39, 40);
    /// Orange, e.g. the border of a frame under human intervention.
    pub const ORANGE: Rgb = Rgb(255, 127, 14);
    /// Blue, the first series colour.
    pub const BLUE: Rgb = Rgb(31, 119, 180);
    /// Green.
    pub const GREEN: Rgb = Rgb(44, 160, 44);
    /// Purple.
    pub const PURPLE: Rgb = Rgb(148, 103, 189);
    /// Grey.
    pub const GREY: Rgb = Rgb(127, 127, 127);
    /// Black.
    pub const BLACK: Rgb = Rgb(0, 0, 0);

    /// The series palette (matplotlib's "tab10" order), cycled by index.
    pub fn palette(i: usize) -> Rgb {
        const P: [Rgb; 8] = [
            Rgb(31, 119, 180),
            Rgb(255, 127, 14),
            Rgb(44, 160, 44),
            Rgb(214, 39, 40),
            Rgb(148, 103, 189),
            Rgb(140, 86, 75),
            Rgb(227, 119, 194),
            Rgb(23, 190, 207),
        ];
        P[i % P.len()]
    }
}

impl From<Rgb> for RGBColor {
    fn from(c: Rgb) -> RGBColor {
        RGBColor(c.0, c.1, c.2)
    }
}
