"""Numba kernels of both renderers for the CPU: the compiled twin of :mod:`..reference`.

Modules: :mod:`.rows` (the packed per-Gaussian rows' columns), :mod:`.tiles` (sorts, tile lists,
depth order, reductions), :mod:`.r` (R, forward and backward), :mod:`.v` (V, forward, median and
backward).

Plain ``@njit`` functions on numpy arrays; the autograd glue lives in :mod:`.cpu`. Work is split
by 16 x 16 tiles: ``n_tasks`` prange tasks, task w running tiles w, w + n_tasks, ... (interleaved,
so every thread gets a share of the costly image regions under numba's static schedule); every
tile's arithmetic, and hence the result, is the same for any thread count and task count. Inside
a tile each Gaussian of its list reaches the pixels of its conservative box (R: all of them, its
per-pair test is one quadratic form; V: those whose centres its silhouette conic can hold,
:func:`_row_span`; box and conic come from the same 1/255 contour, so nothing the reference
composites is left out). The tile is processed Gaussian-major: each Gaussian's packed row is read
once and applied to those pixels.

R (3DGS): the tile list is in camera-z order of the means, which is each pixel's compositing
order, so the Gaussians composite straight into per-pixel accumulators (alpha = o exp(power) of
the EWA conic); a pixel finishes when its next pair would drop T below T_MIN, the tile when all
its pixels have. The backward walks the list back to front from each pixel's last composited
entry (kept by the forward), recovering T_i = T_{i+1} / (1 - a_i).
V (stochastic solid): per pair the exact ray evaluation (q*, t*, precision along the unit ray, the
cross-product form of ``reference.ray_peaks``) into per-pixel slots; each pixel sorts its kept
pairs (alpha >= 1/255) by t* (a stable sort on copies of the keys), composites front to
back and solves the median of the full product T(t) = prod_i T_i(t) (``median.py`` has the
formulas) in float64 by safeguarded Newton-bisection to convergence rather than a fixed number of
steps. With a backward to come, the forward keeps every pixel's sorted pairs (:func:`v_saved_layout`,
float32 for float32 inputs) and the backward reads them instead of evaluating and sorting the pairs
again (:func:`v_backward_saved`); above SAVED_MAX_BYTES it recomputes them (:func:`v_backward`).

Compositing (both modes), with T_i = prod_{j<i} (1 - a_j) and w_i = a_i T_i over the composited
prefix (a pair whose inclusive transmittance would drop below T_MIN ends the pixel; the products
are taken directly, in float64, where the reference sums log(1 - a) in float32):

    dL/dc_i = w_i g_rgb,   dL/df_i = w_i g_f,
    dL/da_i = T_i (g . f_i) - (sum_{j>i} w_j (g . f_j) + g_logT) / (1 - a_i),

evaluated back to front with one running sum per pixel. Each pair's gradient goes to the slot
of its tile-list entry (a tile owns a contiguous range of entries, so no two threads write the
same slot; R sums a Gaussian's pixels in registers and writes its slot once) and the entries are
summed per Gaussian in entry order: deterministic, whatever the number of threads. All
per-pixel arithmetic is float64; the outputs are cast back to the inputs' dtype by the caller.

Per-entry gradient layouts. R: 0-1 means2d, 2-4 conic (xx, xy, yy), 5 opacity, 6-8 colour,
9 camera z. V: 0-8 whitening matrix M (row-major), 9-11 m0 = M mu, 12 opacity, 13-15 colour.
"""

from .r import N_GRAD_R, r_backward, r_forward
from .tiles import bin_tiles, depth_order, gather_rows, reduce_entries
from .v import N_GRAD_V, v_backward, v_backward_saved, v_forward, v_saved_layout

__all__ = ["N_GRAD_R", "N_GRAD_V", "bin_tiles", "depth_order", "gather_rows", "r_backward",
           "r_forward", "reduce_entries", "v_backward", "v_backward_saved", "v_forward", "v_saved_layout"]
