//! Data augmentation: left-right mirroring of a sample.

use gatelight_vision::grid::GridSpec;

/// Mirrors one sample left-right in place: the image's columns, and the label grid's
/// columns with `cx -> 1 - cx` and the orientation negated (gate yaw relative to the
/// heading changes sign in a mirror). An empty cell stays empty.
pub fn mirror_sample(image: &mut [f32], grid: &mut [f32], spec: &GridSpec) {
    for row in image.chunks_exact_mut(spec.width) {
        row.reverse();
    }
    let c = gatelight_vision::grid::CHANNELS;
    for r in 0..spec.rows {
        let cells = &mut grid[r * spec.cols * c..(r + 1) * spec.cols * c];
        for j in 0..spec.cols / 2 {
            for ch in 0..c {
                cells.swap(j * c + ch, (spec.cols - 1 - j) * c + ch);
            }
        }
        for cell in cells.chunks_exact_mut(c) {
            if cell[0] > 0.0 {
                cell[1] = 1.0 - cell[1];
                cell[4] = -cell[4];
            }
        }
    }
}
