//! The ArUco dictionary the boards are printed from; the board itself (pattern, feature
//! points) is [`aerotouch_model::board`], re-exported here.

pub use aerotouch_model::board::*;
use opencv::aruco;
use opencv::core::{Mat, MatTraitConst};

/// The ArUco dictionary of the board (ids 0–3 are used).
pub const ARUCO_DICTIONARY: aruco::PREDEFINED_DICTIONARY_NAME = aruco::PREDEFINED_DICTIONARY_NAME::DICT_4X4_50;

/// The cells of ArUco marker `id` of [`ARUCO_DICTIONARY`], row 0 at the top as printed,
/// `true` for white, border included.
pub fn aruco_cells(id: i32) -> opencv::Result<[[bool; ARUCO_CELLS]; ARUCO_CELLS]> {
    let dictionary = aruco::get_predefined_dictionary(ARUCO_DICTIONARY)?;
    let mut img = Mat::default();
    aruco::draw_marker(&dictionary, id, ARUCO_CELLS as i32, &mut img, 1)?;
    let mut cells = [[false; ARUCO_CELLS]; ARUCO_CELLS];
    for (r, row) in cells.iter_mut().enumerate() {
        for (c, cell) in row.iter_mut().enumerate() {
            *cell = *img.at_2d::<u8>(r as i32, c as i32)? > 127;
        }
    }
    Ok(cells)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aruco_markers_have_a_black_border_and_differ() {
        let a = aruco_cells(0).expect("marker 0");
        let b = aruco_cells(1).expect("marker 1");
        let last = ARUCO_CELLS - 1;
        assert!(a[0].iter().chain(&a[last]).all(|white| !white));
        assert!(a.iter().all(|row| !row[0] && !row[last]));
        assert_ne!(a, b);
    }
}
