//! A dense row-major array of values over a [`CellRect`]: the working form of a region of the
//! grid for algorithms that sweep it (distance transforms, lookup tables, per-scan marks).

use super::index::{CellIndex, CellRect};

/// Largest raster any algorithm of this crate allocates (2²⁶ cells: a 410 m square at 5 cm).
/// Asking for more is an input error (a range reading of kilometres), not a reason to abort.
pub const MAX_RASTER_CELLS: usize = 1 << 26;

/// One value per cell of `rect`, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Raster<T> {
    rect: CellRect,
    values: Vec<T>,
}

impl<T: Copy> Raster<T> {
    /// A raster over `rect` with every cell `value`; `None` when `rect` has more than
    /// [`MAX_RASTER_CELLS`] cells.
    pub fn filled(rect: CellRect, value: T) -> Option<Self> {
        let n = rect.width().checked_mul(rect.height())?;
        (n <= MAX_RASTER_CELLS).then(|| Self { rect, values: vec![value; n] })
    }

    /// `rect`'s cells holding `values`, row-major (one per cell).
    pub(crate) fn with_values(rect: CellRect, values: Vec<T>) -> Self {
        assert_eq!(values.len(), rect.width() * rect.height(), "one value per cell of {rect:?}");
        Self { rect, values }
    }

    /// The cells covered.
    pub fn rect(&self) -> CellRect {
        self.rect
    }

    /// The value of `cell`, or `None` outside the raster.
    pub fn get(&self, cell: CellIndex) -> Option<T> {
        self.rect.index_of(cell).map(|i| self.values[i])
    }

    /// All values, row-major.
    pub fn values(&self) -> &[T] {
        &self.values
    }

    /// All values, row-major, mutably.
    pub fn values_mut(&mut self) -> &mut [T] {
        &mut self.values
    }

    /// The same cells with `f` applied to each value.
    pub fn map<U: Copy>(&self, f: impl Fn(T) -> U) -> Raster<U> {
        Raster { rect: self.rect, values: self.values.iter().map(|&v| f(v)).collect() }
    }
}
