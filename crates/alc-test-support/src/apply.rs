//! The semantics of `MapUpdate` and `GraphUpdate` as the server applies
//! them, written out plainly for the tests: the diff functions' unit tests
//! check that an update reconstructs the new state, and the session tests'
//! fake server rebuilds the state it was sent.

use alc_wire as proto;

/// The map `update` makes of `base`: grown as its `resize` says (new cells
/// unknown), then patched in order.
pub fn apply_map_update(base: &proto::OccupancyGrid, update: &proto::MapUpdate) -> Result<proto::OccupancyGrid, String> {
    let mut map = base.clone();
    if let Some(resize) = &update.resize {
        let origin = resize.origin.unwrap_or_default();
        let base_origin = base.origin.unwrap_or_default();
        if origin.yaw.to_bits() != base_origin.yaw.to_bits() {
            return Err("resize.origin.yaw: not the base's".into());
        }
        // The base's origin in the new grid's frame, in cells.
        let (dx_m, dy_m) = (base_origin.x - origin.x, base_origin.y - origin.y);
        let (sin, cos) = origin.yaw.sin_cos();
        let fx = (dx_m * cos + dy_m * sin) / base.resolution;
        let fy = (-dx_m * sin + dy_m * cos) / base.resolution;
        let (dx, dy) = (fx.round(), fy.round());
        if (fx - dx).abs() > 1e-6 || (fy - dy).abs() > 1e-6 {
            return Err(format!("resize.origin: the base lies at ({fx}, {fy}) cells, not whole ones"));
        }
        let (w, h) = (resize.width as i64, resize.height as i64);
        let (dx, dy) = (dx as i64, dy as i64);
        if w == 0 || h == 0 || dx < 0 || dy < 0 || dx + i64::from(base.width) > w || dy + i64::from(base.height) > h {
            return Err("resize: the base does not lie inside".into());
        }
        let (w, h, dx, dy, bw) = (w as usize, h as usize, dx as usize, dy as usize, base.width as usize);
        let mut data = vec![0xFF; w * h];
        for row in 0..base.height as usize {
            data[(dy + row) * w + dx..(dy + row) * w + dx + bw].copy_from_slice(&base.data[row * bw..(row + 1) * bw]);
        }
        map = proto::OccupancyGrid {
            resolution: base.resolution,
            origin: Some(proto::Pose2D { x: origin.x, y: origin.y, yaw: base_origin.yaw }),
            width: resize.width,
            height: resize.height,
            data,
        };
    }
    let w = map.width as usize;
    for (i, patch) in update.patches.iter().enumerate() {
        let (x, y, pw, ph) = (patch.x as usize, patch.y as usize, patch.width as usize, patch.height as usize);
        if pw == 0 || ph == 0 || x + pw > w || y + ph > map.height as usize || patch.data.len() != pw * ph {
            return Err(format!("patches[{i}]: out of the map or malformed"));
        }
        for row in 0..ph {
            map.data[(y + row) * w + x..(y + row) * w + x + pw].copy_from_slice(&patch.data[row * pw..(row + 1) * pw]);
        }
    }
    Ok(map)
}

/// The graph and lighthouses `update` makes of the base: keyframes updated
/// in place by id or moved by the XORs of `moved_planar` and
/// `moved_spatial` (against the bits of the base's pose as sent), then
/// keyframes, edges and lighthouses appended.
pub fn apply_graph_update(
    base_graph: &proto::PoseGraph,
    base_lighthouses: &[proto::Lighthouse],
    update: &proto::GraphUpdate,
) -> Result<(proto::PoseGraph, Vec<proto::Lighthouse>), String> {
    let robot_keyframe_id = update.robot_keyframe_id.ok_or("graph_update.robot_keyframe_id: required")?;
    let mut updates = std::collections::HashMap::new();
    for k in &update.updated_keyframes {
        if updates.insert(k.id, *k).is_some() {
            return Err(format!("updated_keyframes: {} twice", k.id));
        }
    }
    let mut moves = std::collections::HashMap::new();
    if let Some(m) = &update.moved_planar {
        if [m.x_xor.len(), m.y_xor.len(), m.yaw_xor.len()].iter().any(|&n| n != m.ids.len()) {
            return Err("moved_planar: columns of different lengths".into());
        }
        for (i, &id) in m.ids.iter().enumerate() {
            if updates.contains_key(&id) || moves.insert(id, (m.x_xor[i], m.y_xor[i], m.yaw_xor[i])).is_some() {
                return Err(format!("moved_planar: {id} twice"));
            }
        }
    }
    let mut spatial_moves = std::collections::HashMap::new();
    if let Some(m) = &update.moved_spatial {
        let columns = [&m.x_xor, &m.y_xor, &m.z_xor, &m.qx_xor, &m.qy_xor, &m.qz_xor, &m.qw_xor];
        if columns.iter().any(|c| c.len() != m.ids.len()) {
            return Err("moved_spatial: columns of different lengths".into());
        }
        for (i, &id) in m.ids.iter().enumerate() {
            let row = columns.map(|c| c[i]);
            if updates.contains_key(&id) || moves.contains_key(&id) || spatial_moves.insert(id, row).is_some() {
                return Err(format!("moved_spatial: {id} twice"));
            }
        }
    }
    let mut keyframes = Vec::with_capacity(base_graph.keyframes.len() + update.added_keyframes.len());
    for k in &base_graph.keyframes {
        let mut k = updates.remove(&k.id).unwrap_or(*k);
        if let Some((x, y, yaw)) = moves.remove(&k.id) {
            let Some(proto::keyframe::Pose::Planar(p)) = k.pose.as_mut() else { return Err(format!("moved_planar: {} is not planar", k.id)) };
            p.x = f64::from_bits(p.x.to_bits() ^ x);
            p.y = f64::from_bits(p.y.to_bits() ^ y);
            p.yaw = f64::from_bits(p.yaw.to_bits() ^ yaw);
        }
        if let Some([x, y, z, qx, qy, qz, qw]) = spatial_moves.remove(&k.id) {
            let Some(proto::keyframe::Pose::Spatial(proto::Pose3D { position: Some(p), orientation: Some(q) })) = k.pose.as_mut() else {
                return Err(format!("moved_spatial: {} is not spatial with a position and an orientation", k.id));
            };
            let xor = |v: &mut f64, bits: u64| *v = f64::from_bits(v.to_bits() ^ bits);
            xor(&mut p.x, x);
            xor(&mut p.y, y);
            xor(&mut p.z, z);
            xor(&mut q.x, qx);
            xor(&mut q.y, qy);
            xor(&mut q.z, qz);
            xor(&mut q.w, qw);
        }
        keyframes.push(k);
    }
    if let Some(id) = moves.keys().next() {
        return Err(format!("moved_planar: no keyframe {id} in the base"));
    }
    if let Some(id) = spatial_moves.keys().next() {
        return Err(format!("moved_spatial: no keyframe {id} in the base"));
    }
    if let Some(id) = updates.keys().next() {
        return Err(format!("updated_keyframes: no keyframe {id} in the base"));
    }
    keyframes.extend_from_slice(&update.added_keyframes);
    let mut edges = base_graph.edges.clone();
    edges.extend_from_slice(&update.added_edges);
    let mut lighthouses = base_lighthouses.to_vec();
    lighthouses.extend_from_slice(&update.added_lighthouses);
    Ok((proto::PoseGraph { keyframes, edges, robot_keyframe_id: Some(robot_keyframe_id) }, lighthouses))
}
