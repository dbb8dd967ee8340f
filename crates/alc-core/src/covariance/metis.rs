//! The nested-dissection ordering of `Λ` by METIS (FFI to `metis-sys`),
//! used for large systems instead of faer's AMD.

/// A nested-dissection ordering (`METIS_NodeND`) of the graph of `n`
/// variable blocks whose neighbours are `neighbours` (each list may hold
/// repeats; no self loops), expanded to `dim` columns per block:
/// `(forward, inverse)` with `forward[new] = old`. `None` when METIS fails
/// or the graph is too large for its 32-bit indices.
pub(crate) fn nested_dissection(n: usize, dim: usize, mut neighbours: Vec<Vec<i32>>) -> Option<(Vec<usize>, Vec<usize>)> {
    if n == 0 || n >= i32::MAX as usize / 2 || neighbours.len() != n {
        return None;
    }
    let mut xadj = Vec::with_capacity(n + 1);
    let mut adjncy = Vec::new();
    xadj.push(0i32);
    for list in &mut neighbours {
        list.sort_unstable();
        list.dedup();
        adjncy.extend_from_slice(list);
        xadj.push(i32::try_from(adjncy.len()).ok()?);
    }
    drop(neighbours);
    let mut nvtxs = n as i32;
    let mut perm = vec![0i32; n];
    let mut iperm = vec![0i32; n];
    // SAFETY: METIS_NodeND reads `nvtxs`, the CSR arrays `xadj`
    // (nvtxs + 1 entries) and `adjncy` (xadj[nvtxs] entries, symmetric,
    // no self loops), with no vertex weights and default options (null
    // pointers are its documented defaults), and writes `nvtxs` entries
    // to each of `perm` and `iperm`. All are live, correctly sized and
    // not aliased for the call; METIS keeps no pointer after it returns.
    let status = unsafe {
        metis_sys::METIS_NodeND(
            &mut nvtxs,
            xadj.as_mut_ptr(),
            adjncy.as_mut_ptr(),
            std::ptr::null_mut(),
            std::ptr::null_mut(),
            perm.as_mut_ptr(),
            iperm.as_mut_ptr(),
        )
    };
    if status != metis_sys::rstatus_et_METIS_OK {
        return None;
    }
    let d = dim;
    let mut forward = Vec::with_capacity(n * d);
    for &old in &perm {
        let old = usize::try_from(old).ok().filter(|&o| o < n)?;
        forward.extend((0..d).map(|k| old * d + k));
    }
    let mut inverse = vec![0; n * d];
    for (new, &old) in forward.iter().enumerate() {
        inverse[old] = new;
    }
    Some((forward, inverse))
}

/// Variable blocks from which `Λ` is ordered by nested dissection
/// ([`Linearization::nested_dissection`](super::Linearization::nested_dissection)) instead of AMD. On large
/// exploration graphs nested dissection leaves much less fill, so the
/// factor is smaller and faster to compute; on smaller ones METIS's own
/// running time outweighs what it saves, and AMD is faster. The threshold, a
/// power of two, lies between the sizes at which AMD was still the faster
/// and nested dissection already was on the generated explorations of the
/// `dopt_scale` bench (ordering, analysis and numeric factorization
/// together).
pub const NESTED_DISSECTION_FROM_BLOCKS: usize = 65_536;
