//! The SVG drawing of a decision (`alc_cli::render`): its structure on real
//! scenarios, its size on a large map, and its robustness to bad input.

use alc_wire::{self as proto, compute_target_response::Outcome};
use alc_cli::labels::{LabelBox, label_box};
use alc_cli::fmt_number::{MAX_NUMBER_CHARS, count};
use alc_cli::render::{CROP_PAD, LOOP_DENSE_WIDTH, LOOP_INK_FRACTION, RenderError, RenderOptions, render_svg};
use proptest::prelude::*;
use roxmltree::{Document, Node};
use std::path::Path;

/// Every id the module documents.
const IDS: [&str; 12] = [
    "map",
    "odometry-edges",
    "loop-closure-edges",
    "keyframes",
    "path",
    "lighthouses",
    "candidates",
    "target",
    "robot",
    "labels",
    "legend",
    "key-numbers",
];

/// The response the service gives `request`, computed in-process.
fn plan(request: &proto::ComputeTargetRequest) -> proto::ComputeTargetResponse {
    let problem = alc::api::compute_target_problem(request.clone()).expect("valid request");
    let decision = alc_core::planner::compute_target(&problem).expect("planned");
    alc::api::response::compute_target_response(&problem.graph, &decision, usize::MAX, usize::MAX).unwrap()
}

/// Writes `svg` to `$ALC_RENDER_DIR/name` when that variable is set, to
/// look at the pictures.
fn keep(name: &str, svg: &str) {
    if let Some(dir) = std::env::var_os("ALC_RENDER_DIR") {
        std::fs::write(Path::new(&dir).join(name), svg).expect("write the SVG");
        let png = alc_cli::png::Rasterizer::with_system_fonts().png(svg).expect("a PNG");
        std::fs::write(Path::new(&dir).join(name).with_extension("png"), png).expect("write the PNG");
    }
}

/// The map area: the rectangle of the `map-area` clip path.
fn map_area(doc: &Document) -> LabelBox {
    let clip = by_id(doc, "map-area").expect("a map-area clip path");
    let rect = clip.first_element_child().expect("a rect");
    let (x, y) = (number(&rect, "x"), number(&rect, "y"));
    LabelBox { x0: x, y0: y, x1: x + number(&rect, "width"), y1: y + number(&rect, "height") }
}

/// Whether `p` lies in `area` at least `inset` pixels from its edges.
fn inside(area: &LabelBox, p: (f64, f64), inset: f64) -> bool {
    p.0 >= area.x0 + inset && p.0 <= area.x1 - inset && p.1 >= area.y0 + inset && p.1 <= area.y1 - inset
}

/// The boxes of the texts in the `labels` group, with their texts.
fn label_boxes(doc: &Document) -> Vec<(String, LabelBox)> {
    let group = by_id(doc, "labels").unwrap();
    group
        .children()
        .filter(|n| n.has_tag_name("text"))
        .map(|t| {
            let text: String = t.children().filter(|n| n.is_text()).filter_map(|n| n.text()).collect();
            let b = label_box(&text, number(&t, "x"), number(&t, "y"));
            (text, b)
        })
        .collect()
}

/// Parses `svg`, checks it is an SVG document with every documented id, and
/// returns it.
fn parse(svg: &str) -> Document<'_> {
    let doc = Document::parse(svg).unwrap_or_else(|e| panic!("not well-formed XML: {e}"));
    let root = doc.root_element();
    assert_eq!(root.tag_name().name(), "svg");
    assert_eq!(root.tag_name().namespace(), Some("http://www.w3.org/2000/svg"));
    for attribute in ["width", "height", "viewBox"] {
        assert!(root.attribute(attribute).is_some(), "the svg element has no {attribute}");
    }
    for id in IDS {
        assert!(by_id(&doc, id).is_some(), "no element with id {id}");
    }
    assert!(!svg.contains("NaN") && !svg.contains("inf"), "a non-finite number was written");
    doc
}

fn by_id<'a, 'i>(doc: &'a Document<'i>, id: &str) -> Option<Node<'a, 'i>> {
    doc.descendants().find(|n| n.attribute("id") == Some(id))
}

fn has_class(node: &Node, class: &str) -> bool {
    node.attribute("class").is_some_and(|c| c.split_whitespace().any(|c| c == class))
}

/// The candidate elements, in document order.
fn candidate_nodes<'a, 'i>(doc: &'a Document<'i>) -> Vec<Node<'a, 'i>> {
    doc.descendants().filter(|n| has_class(n, "candidate")).collect()
}

/// All text under `node`.
fn text_of(node: Node) -> String {
    node.descendants().filter(|n| n.is_text()).filter_map(|n| n.text()).collect::<Vec<_>>().join(" ")
}

fn number(node: &Node, attribute: &str) -> f64 {
    node.attribute(attribute)
        .unwrap_or_else(|| panic!("no {attribute}"))
        .parse()
        .unwrap_or_else(|e| panic!("{attribute}: {e}"))
}

/// The map's `matrix(a b c d e f)`: grid cells to pixels.
fn map_matrix(doc: &Document) -> [f64; 6] {
    let transform = by_id(doc, "map").unwrap().attribute("transform").expect("the map has a transform");
    let inner = transform.strip_prefix("matrix(").and_then(|t| t.strip_suffix(')')).expect("a matrix transform");
    let v: Vec<f64> = inner.split_whitespace().map(|v| v.parse().expect("a number")).collect();
    v.try_into().expect("six numbers")
}

/// Pixel position of map-frame point `(x, y)` in the picture of `map`.
fn to_px(doc: &Document, map: &proto::OccupancyGrid, (x, y): (f64, f64)) -> (f64, f64) {
    let [a, b, c, d, e, f] = map_matrix(doc);
    let o = map.origin.unwrap_or_default();
    let (s, co) = o.yaw.sin_cos();
    let (dx, dy) = (x - o.x, y - o.y);
    let (i, j) = ((co * dx + s * dy) / map.resolution, (-s * dx + co * dy) / map.resolution);
    (a * i + c * j + e, b * i + d * j + f)
}

fn assert_near(actual: (f64, f64), expected: (f64, f64), what: &str) {
    let error = (actual.0 - expected.0).hypot(actual.1 - expected.1);
    assert!(error < 0.2, "{what}: at {actual:?}, expected {expected:?}");
}

/// The points of the `<polyline>` in the `path` group.
fn path_points(doc: &Document) -> Vec<(f64, f64)> {
    let group = by_id(doc, "path").unwrap();
    let Some(polyline) = group.children().find(|n| n.has_tag_name("polyline")) else { return vec![] };
    polyline
        .attribute("points")
        .unwrap()
        .split_whitespace()
        .map(|p| {
            let (x, y) = p.split_once(',').expect("x,y");
            (x.parse().unwrap(), y.parse().unwrap())
        })
        .collect()
}

fn status_class(c: &proto::Candidate) -> &'static str {
    match c.status() {
        proto::CandidateStatus::Evaluated => "evaluated",
        proto::CandidateStatus::Pruned => "pruned",
        proto::CandidateStatus::Unreachable => "unreachable",
        proto::CandidateStatus::Excluded | proto::CandidateStatus::Unspecified => "unspecified",
    }
}

#[test]
fn fig1_picture_shows_the_decision() {
    let request = alc_scenarios::fig1_loop();
    let response = plan(&request);
    let options = RenderOptions { title: Some("Fig. 1 loop".to_owned()), ..Default::default() };
    let svg = render_svg(&request, &response, &options).expect("rendered");
    keep("fig1.svg", &svg);
    eprintln!("fig1: {} bytes, {} candidates", svg.len(), response.candidates.len());
    let doc = parse(&svg);
    let map = request.map.as_ref().unwrap();
    let graph = request.graph.as_ref().unwrap();

    // Candidates: one element each, in order, with their status.
    let nodes = candidate_nodes(&doc);
    assert_eq!(nodes.len(), response.candidates.len());
    assert!(!nodes.is_empty(), "fig1 has candidates");
    for (node, c) in nodes.iter().zip(&response.candidates) {
        assert_eq!(number(node, "data-index") as u32, c.index);
        assert!(has_class(node, status_class(c)), "candidate {} is not {}", c.index, status_class(c));
        let title = node.children().find(|n| n.has_tag_name("title")).expect("a tooltip");
        assert!(text_of(title).contains(&format!("candidate #{}", c.index)));
    }
    let pruned = response.candidates.iter().filter(|c| c.status() == proto::CandidateStatus::Pruned).count();
    assert_eq!(nodes.iter().filter(|n| has_class(n, "pruned")).count(), pruned);

    // The target, ringed at its position, where the path ends.
    let Some(Outcome::Target(target)) = &response.outcome else { panic!("fig1 has a target") };
    let ring_node = by_id(&doc, "target").unwrap();
    assert_eq!(number(&ring_node, "data-index") as u32, target.index);
    let pose = target.representative_pose.unwrap();
    assert!((number(&ring_node, "data-x") - pose.x).abs() < 1e-3);
    assert!((number(&ring_node, "data-y") - pose.y).abs() < 1e-3);
    let ring = ring_node.descendants().find(|n| has_class(n, "target-mark")).expect("a ring");
    let ring_at = (number(&ring, "cx"), number(&ring, "cy"));
    assert_near(ring_at, to_px(&doc, map, (pose.x, pose.y)), "the target ring");
    let points = path_points(&doc);
    assert_eq!(points.len(), response.path.len());
    assert!(points.len() >= 2);
    assert_near(*points.last().unwrap(), ring_at, "the end of the path");
    let robot = graph.keyframes.iter().find(|k| Some(k.id) == graph.robot_keyframe_id).unwrap();
    let Some(proto::keyframe::Pose::Planar(r)) = robot.pose else { panic!("planar") };
    let start = to_px(&doc, map, (r.x, r.y));
    assert!((points[0].0 - start.0).hypot(points[0].1 - start.1) < 10.0, "the path starts at the robot");
    assert_eq!(number(&by_id(&doc, "robot").unwrap(), "data-id") as u64, robot.id);

    // The graph: a dot per keyframe, odometry edges, no loop closure.
    let dots = by_id(&doc, "keyframes").unwrap().first_element_child().unwrap();
    assert_eq!(dots.attribute("d").unwrap().matches('M').count(), graph.keyframes.len());
    assert!(by_id(&doc, "odometry-edges").unwrap().has_children());
    assert!(!by_id(&doc, "loop-closure-edges").unwrap().has_children());

    // North up: the map's y axis runs up the page.
    let [_, _, _, d, _, _] = map_matrix(&doc);
    assert!(d < 0.0);

    // The key numbers and the legend.
    let numbers = text_of(by_id(&doc, "key-numbers").unwrap());
    let reward = target.reward.expect("the target has a reward");
    assert!(numbers.contains(&format!("{reward:.3}")), "no reward in {numbers}");
    assert!(numbers.contains(&format!("{:.2} m", target.map_distance.unwrap())), "no l_M in {numbers}");
    assert!(numbers.contains(&format!("{:.2} m", target.graph_distance)), "no l_G in {numbers}");
    for symbol in ["l_M", "l_G", "ΔU", "P_LC", "R ", "A* calls"] {
        assert!(numbers.contains(symbol), "no {symbol} in {numbers}");
    }
    let legend = by_id(&doc, "legend").unwrap();
    assert!(legend.descendants().filter(|n| n.has_tag_name("text")).count() >= 12);
    assert!(text_of(legend).contains("pruned"));
    let title = doc.root_element().first_element_child().unwrap();
    assert_eq!(text_of(title), "Fig. 1 loop");
}

#[test]
fn no_target_is_explained() {
    let mut request = alc_scenarios::fig1_loop();
    request.parameters = Some(proto::PlannerParameters { min_graph_distance: Some(1e6), ..Default::default() });
    let response = plan(&request);
    assert!(matches!(response.outcome, Some(Outcome::NoTargetReason(_))));
    let svg = render_svg(&request, &response, &RenderOptions::default()).expect("rendered");
    let doc = parse(&svg);
    assert!(text_of(by_id(&doc, "key-numbers").unwrap()).contains("NO_CANDIDATES"));
    assert!(!by_id(&doc, "target").unwrap().has_children());
    assert!(path_points(&doc).is_empty());
    assert!(candidate_nodes(&doc).is_empty());
}

#[test]
fn warehouse_picture_stays_small() {
    use alc_scenarios::exploration::{Exploration, ExplorationConfig};
    let yaml = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../../data/maps/warehouse.yaml"));
    let grid = alc_formats::ros_map::read_ros_map(yaml).expect("the warehouse map");
    let config = ExplorationConfig { target_keyframes: 300, ..Default::default() };
    let run = Exploration::generate(&grid, &config, 1).expect("an exploration");
    let request = run.request(alc_formats::grid_to_proto(&grid));
    let response = plan(&request);
    let options = RenderOptions { title: Some("warehouse, 300 keyframes".to_owned()), ..Default::default() };
    let svg = render_svg(&request, &response, &options).expect("rendered");
    keep("warehouse.svg", &svg);
    eprintln!("warehouse@300: {} bytes, {} candidates", svg.len(), response.candidates.len());
    assert!(svg.len() < 3_000_000, "{} bytes", svg.len());
    let doc = parse(&svg);
    assert_eq!(candidate_nodes(&doc).len(), response.candidates.len());
    let graph = request.graph.as_ref().unwrap();
    let loop_closures = graph.edges.iter().filter(|e| e.kind() == proto::EdgeKind::LoopClosure).count();
    assert_eq!(by_id(&doc, "loop-closure-edges").unwrap().has_children(), loop_closures > 0);
    let lighthouses = by_id(&doc, "lighthouses").unwrap().children().filter(|n| has_class(n, "lighthouse")).count();
    assert_eq!(lighthouses, request.lighthouses.len());
    // The longer side of the map area is the requested 1200 px, and it
    // holds every keyframe, candidate and path point away from its edges.
    let area = map_area(&doc);
    let longest = (area.x1 - area.x0).max(area.y1 - area.y0);
    assert!((longest - 1200.0).abs() < 1.0, "longest side {longest} px");
    let map = request.map.as_ref().unwrap();
    for k in &graph.keyframes {
        let Some(proto::keyframe::Pose::Planar(p)) = k.pose else { panic!("planar") };
        assert!(inside(&area, to_px(&doc, map, (p.x, p.y)), CROP_PAD - 0.5), "keyframe {} is cut", k.id);
    }
    for c in &response.candidates {
        let p = c.representative_pose.unwrap();
        assert!(inside(&area, to_px(&doc, map, (p.x, p.y)), CROP_PAD - 0.5), "candidate {} is cut", c.index);
    }
    for p in &response.path {
        assert!(inside(&area, to_px(&doc, map, (p.x, p.y)), CROP_PAD - 0.5), "path point {p:?} is cut");
    }
}

/// A small run in a big, mostly unknown map: the picture shows the run
/// and the known cells, not the unknown rest.
#[test]
fn sparse_map_is_cropped() {
    let mut request = alc_scenarios::fig1_loop();
    // The 20 m × 12 m fig1 grid (0.1 m cells) in the corner of a 200 m ×
    // 200 m unknown one.
    let small = request.map.take().unwrap();
    let n = 2000u32;
    let mut data = vec![255u8; (n * n) as usize];
    for j in 0..small.height as usize {
        let row = &small.data[j * small.width as usize..(j + 1) * small.width as usize];
        data[j * n as usize..j * n as usize + row.len()].copy_from_slice(row);
    }
    let big = proto::OccupancyGrid { width: n, height: n, data, ..small.clone() };
    request.map = Some(small);
    let response = plan(&request);
    request.map = Some(big);
    let svg = render_svg(&request, &response, &RenderOptions::default()).expect("rendered");
    keep("sparse.svg", &svg);
    let doc = parse(&svg);
    let area = map_area(&doc);
    let map = request.map.as_ref().unwrap();
    // The known 20 m × 12 m fill the area but for the padding: at least
    // 95 % of its width.
    let (left, right) = (to_px(&doc, map, (0.0, 0.0)), to_px(&doc, map, (20.0, 12.0)));
    let shown = (right.0 - left.0) / (area.x1 - area.x0 - 2.0 * CROP_PAD);
    assert!(shown > 0.95, "the known cells take {shown} of the width");
    assert!((area.x1 - area.x0 - 1200.0).abs() < 1.0);
    assert!(inside(&area, left, CROP_PAD - 0.5) && inside(&area, right, CROP_PAD - 0.5));
    // Before the crop the grid's 200 m took the 1200 px: 6 px per metre.
    let [a, ..] = map_matrix(&doc);
    assert!(a / map.resolution > 50.0, "{} px per metre", a / map.resolution);
}

#[test]
fn the_path_is_drawn_over_the_target_ring() {
    let request = alc_scenarios::fig1_loop();
    let response = plan(&request);
    let svg = render_svg(&request, &response, &RenderOptions::default()).expect("rendered");
    let doc = parse(&svg);
    let order = |id: &str| doc.descendants().position(|n| n.attribute("id") == Some(id)).unwrap();
    assert!(order("path") > order("target") && order("target") > order("candidates"));
    assert!(order("loop-closure-edges") > order("lighthouses") && order("lighthouses") > order("odometry-edges"));
    assert!(order("labels") > order("path") && order("labels") > order("robot"));
    let ring = by_id(&doc, "target").unwrap().descendants().find(|n| has_class(n, "target-mark")).unwrap();
    let end = by_id(&doc, "path").unwrap().descendants().find(|n| has_class(n, "path-end")).expect("a path end");
    assert_near((number(&end, "cx"), number(&end, "cy")), (number(&ring, "cx"), number(&ring, "cy")), "the path end");
    assert_eq!(ring.attribute("class"), Some("target-mark"));
    assert!(svg.contains(".target-mark{fill:none"), "the ring is hollow");
}

/// Forty lighthouses on the few keyframes of one corner: labels never
/// overlap, those without room are left off and counted, every star keeps
/// its tooltip.
#[test]
fn crowded_lighthouse_labels_do_not_overlap() {
    let mut request = alc_scenarios::fig1_loop();
    let graph = request.graph.as_ref().unwrap();
    let ids: Vec<u64> = graph.keyframes.iter().map(|k| k.id).take(6).collect();
    request.lighthouses =
        (0..40u64).map(|k| proto::Lighthouse { id: 1000 + k, keyframe_ids: vec![ids[k as usize % 6], ids[(k as usize / 6) % 6]] }).collect();
    let response = plan(&request);
    let svg = render_svg(&request, &response, &RenderOptions::default()).expect("rendered");
    keep("lighthouses.svg", &svg);
    let doc = parse(&svg);
    let labels = label_boxes(&doc);
    let area = map_area(&doc);
    for (i, (text, a)) in labels.iter().enumerate() {
        assert!(a.x0 >= area.x0 && a.x1 <= area.x1 && a.y0 >= area.y0 && a.y1 <= area.y1, "{text} leaves the map");
        for (other, b) in &labels[i + 1..] {
            assert!(!a.overlaps(b), "{text} {a:?} overlaps {other} {b:?}");
        }
    }
    let lighthouse_labels = labels.iter().filter(|(t, _)| t.starts_with('L')).count();
    assert!((3..40).contains(&lighthouse_labels), "{lighthouse_labels} lighthouse labels");
    assert!(labels.iter().any(|(t, _)| t == "τ*") && labels.iter().any(|(t, _)| t == "robot"));
    let legend = text_of(by_id(&doc, "legend").unwrap());
    assert!(legend.contains(&format!("{} of 40 lighthouse labels left off", 40 - lighthouse_labels)), "{legend}");
    let stars: Vec<_> = by_id(&doc, "lighthouses").unwrap().children().filter(|n| has_class(n, "lighthouse")).collect();
    assert_eq!(stars.len(), 40);
    for star in stars {
        let id = number(&star, "data-id");
        assert!(text_of(star).contains(&format!("lighthouse L{id}")));
    }
}

/// 10,000 loop closures across the run: drawn thin, an even sample within
/// the ink budget, said in the legend, and not a solid mass in the PNG; a
/// loop closure of length zero gets its ring.
#[test]
fn dense_loop_closures_are_thinned() {
    let mut request = alc_scenarios::fig1_loop();
    let graph = request.graph.as_mut().unwrap();
    let n = graph.keyframes.len() as u64;
    let first = graph.keyframes[0].id;
    let mut state = 12345u64;
    for _ in 0..10_000 {
        state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        let (a, b) = ((state >> 20) % n, (state >> 40) % n);
        graph.edges.push(proto::Edge { from_id: first + a, to_id: first + b, kind: proto::EdgeKind::LoopClosure as i32, ..Default::default() });
    }
    let svg = render_svg(&request, &Default::default(), &RenderOptions::default()).expect("rendered");
    keep("loop-closures.svg", &svg);
    let doc = parse(&svg);
    let group = by_id(&doc, "loop-closure-edges").unwrap();
    assert_eq!(group.attribute("class"), Some("loop-closure-dense"));
    let (drawn, total) = (number(&group, "data-drawn") as usize, number(&group, "data-total") as usize);
    assert_eq!(total, 10_000);
    assert!(drawn > 50 && drawn < 2_000, "{drawn} drawn");
    // The drawn lines' ink (length × width) is within the budget.
    let lines = group.children().find(|n| n.has_tag_name("path") && n.attribute("class").is_none()).unwrap();
    let d = lines.attribute("d").unwrap();
    let mut ink = 0.0;
    for segment in d.split('M').filter(|s| !s.is_empty()) {
        let xy: Vec<f64> = segment.split(['L', ',']).map(|v| v.parse().unwrap()).collect();
        ink += ((xy[2] - xy[0]).hypot(xy[3] - xy[1]) + LOOP_DENSE_WIDTH) * LOOP_DENSE_WIDTH;
    }
    let area = map_area(&doc);
    let budget = (area.x1 - area.x0) * (area.y1 - area.y0) * LOOP_INK_FRACTION;
    assert_eq!(d.matches('M').count(), drawn);
    assert!(ink <= budget && ink > budget * 0.9, "ink {ink}, budget {budget}");
    let legend = text_of(by_id(&doc, "legend").unwrap());
    assert!(legend.contains(&format!("loop closures: {} of 10,000 drawn", count(drawn as u64))), "{legend}");
    assert!(legend.contains("an even sample") && legend.contains("loop closures thin"), "{legend}");
    assert!(svg.len() < 1_000_000, "{} bytes", svg.len());
    // In the PNG, green covers well under half of the run's rectangle
    // (2 m to 18 m by 2 m to 10 m), where every loop closure lies.
    let image = png_image(&svg);
    let map = request.map.as_ref().unwrap();
    let (a, b) = (to_px(&doc, map, (2.0, 2.0)), to_px(&doc, map, (18.0, 10.0)));
    let (mut green, mut all) = (0, 0);
    for x in a.0 as u32..b.0 as u32 {
        for y in b.1 as u32..a.1 as u32 {
            let [r, g, b, _] = image.get_pixel(x, y).0;
            all += 1;
            if g > r.saturating_add(40) && g > b.saturating_add(40) {
                green += 1;
            }
        }
    }
    assert!(f64::from(green) < 0.5 * f64::from(all), "{green} of {all} pixels green");

    // One loop closure of length zero: drawn, at full width, and ringed.
    let mut request = alc_scenarios::fig1_loop();
    let graph = request.graph.as_mut().unwrap();
    graph.edges.push(proto::Edge { from_id: first + 3, to_id: first + 3, kind: proto::EdgeKind::LoopClosure as i32, ..Default::default() });
    let svg = render_svg(&request, &Default::default(), &RenderOptions::default()).expect("rendered");
    let doc = parse(&svg);
    let group = by_id(&doc, "loop-closure-edges").unwrap();
    assert_eq!(group.attribute("class"), Some("loop-closure"));
    assert_eq!(number(&group, "data-drawn"), 1.0);
    let ring = group.children().find(|n| has_class(n, "loop-closure-ring")).expect("a ring");
    assert_eq!(ring.attribute("d").unwrap().matches('M').count(), 1);
}

/// `svg` as a PNG, decoded.
fn png_image(svg: &str) -> image::RgbaImage {
    let png = alc_cli::png::Rasterizer::with_system_fonts().png(svg).expect("a PNG");
    image::load_from_memory_with_format(&png, image::ImageFormat::Png).expect("decodes").to_rgba8()
}

/// Neighbor D-opt sized numbers (1e18) and the largest counts stay short.
#[test]
fn huge_numbers_fit_the_panel() {
    let mut request = alc_scenarios::fig1_loop();
    request.parameters =
        Some(proto::PlannerParameters { metric: proto::UncertaintyMetric::NeighborDOpt as i32, ..Default::default() });
    let mut response = plan(&alc_scenarios::fig1_loop());
    let Some(Outcome::Target(t)) = &mut response.outcome else { panic!("a target") };
    t.uncertainty_reduction = Some(1.234e18);
    t.reward = Some(-9.87e21);
    t.graph_distance = 123_456.789;
    t.map_distance = Some(4.5e-7);
    response.statistics = Some(proto::PlanningStatistics {
        candidate_count: u32::MAX,
        astar_calls: 1_234_567,
        cells_expanded: u64::MAX,
        compute_seconds: 12_345.0,
        ..Default::default()
    });
    let svg = render_svg(&request, &response, &RenderOptions::default()).expect("rendered");
    keep("huge-numbers.svg", &svg);
    let doc = parse(&svg);
    let numbers = by_id(&doc, "key-numbers").unwrap();
    let values: Vec<String> = numbers.descendants().filter(|n| has_class(n, "end")).map(text_of).collect();
    assert!(values.len() >= 10);
    for v in &values {
        assert!(v.chars().count() <= MAX_NUMBER_CHARS + 3, "{v:?} is too long");
    }
    let all = values.join(" | ");
    for expected in ["1.23e18", "-9.87e21", "123,456.79 m", "4.50e-7 m", "4.29e9", "1,234,567", "1.84e19", "1.23e7 ms"] {
        assert!(all.contains(expected), "no {expected} in {all}");
    }
}

/// The PNG of a decision: a PNG file of the SVG's size with a picture in
/// it.
#[test]
fn png_of_a_decision() {
    let request = alc_scenarios::fig1_loop();
    let response = plan(&request);
    let svg = render_svg(&request, &response, &RenderOptions { max_side_px: 600, title: Some("fig1".into()) }).unwrap();
    let rasterizer = alc_cli::png::Rasterizer::with_system_fonts();
    let png = rasterizer.png(&svg).expect("a PNG");
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    assert!(png.len() > 5_000, "{} bytes", png.len());
    let image = image::load_from_memory_with_format(&png, image::ImageFormat::Png).expect("decodes").to_rgba8();
    let doc = parse(&svg);
    let root = doc.root_element();
    assert_eq!(f64::from(image.width()), number(&root, "width"));
    assert_eq!(f64::from(image.height()), number(&root, "height"));
    let colours: std::collections::HashSet<[u8; 4]> = image.pixels().map(|p| p.0).collect();
    assert!(colours.len() > 20, "{} colours", colours.len());
    // The target ring's pink is painted where the ring is.
    let ring = by_id(&doc, "target").unwrap().descendants().find(|n| has_class(n, "target-mark")).unwrap();
    let (cx, cy, r) = (number(&ring, "cx"), number(&ring, "cy"), number(&ring, "r"));
    let pink = (0..64).any(|k| {
        let a = f64::from(k) / 64.0 * std::f64::consts::TAU;
        let p = image.get_pixel((cx + r * a.cos()).round() as u32, (cy + r * a.sin()).round() as u32).0;
        p[0] > 200 && p[1] < 100 && p[2] > 100
    });
    assert!(pink, "no pink on the target ring");
    if rasterizer.font_count() > 0 {
        // Text is drawn: the heading's row has dark pixels left of the map.
        let dark = (0..200).any(|x| (20..50).any(|y| image.get_pixel(x, y).0[0] < 80));
        assert!(dark, "no heading text");
    }
}

/// A 2000 × 2000 grid of rooms: runs merged across rows keep it small.
#[test]
fn large_structured_map_stays_small() {
    let n = 2000u32;
    let data: Vec<u8> = (0..n * n)
        .map(|k| {
            let (i, j) = (k % n, k / n);
            let wall = i % 200 < 3 || j % 250 < 3;
            let door = (i % 200 > 80 && i % 200 < 120) || (j % 250 > 100 && j % 250 < 150);
            match (wall && !door, i > 1900) {
                (_, true) => 255,
                (true, false) => 100,
                (false, false) => 0,
            }
        })
        .collect();
    let map = proto::OccupancyGrid { resolution: 0.05, origin: None, width: n, height: n, data };
    let request = proto::ComputeTargetRequest { graph: Some(Default::default()), map: Some(map), ..Default::default() };
    let svg = render_svg(&request, &Default::default(), &RenderOptions::default()).expect("rendered");
    eprintln!("2000 × 2000 rooms: {} bytes", svg.len());
    assert!(svg.len() < 500_000, "{} bytes", svg.len());
    parse(&svg);
}

#[test]
fn malformed_requests_are_errors() {
    let good = alc_scenarios::fig1_loop();
    let response = plan(&good);
    let options = RenderOptions::default();
    let with_map = |f: &dyn Fn(&mut proto::OccupancyGrid)| {
        let mut r = good.clone();
        f(r.map.as_mut().unwrap());
        render_svg(&r, &response, &options)
    };

    let no_map = proto::ComputeTargetRequest { map: None, ..good.clone() };
    assert_eq!(render_svg(&no_map, &response, &options), Err(RenderError::MissingMap));
    let no_graph = proto::ComputeTargetRequest { graph: None, ..good.clone() };
    assert_eq!(render_svg(&no_graph, &response, &options), Err(RenderError::MissingGraph));
    assert!(matches!(
        with_map(&|m| {
            m.data.pop();
        }),
        Err(RenderError::MapSizeMismatch { .. })
    ));
    assert!(matches!(with_map(&|m| m.width += 1), Err(RenderError::MapSizeMismatch { .. })));
    assert!(matches!(
        with_map(&|m| {
            m.width = 0;
            m.data.clear()
        }),
        Err(RenderError::EmptyMap { .. })
    ));
    for resolution in [0.0, -0.1, f64::NAN, f64::INFINITY, 1e300] {
        let e = with_map(&|m| m.resolution = resolution).expect_err("a bad resolution");
        assert!(matches!(e, RenderError::BadResolution { .. }));
        assert!(e.to_string().starts_with("request.map.resolution"), "{e}");
    }
    let bad_origin = with_map(&|m| m.origin = Some(proto::Pose2D { x: f64::NAN, y: 0.0, yaw: 0.0 }));
    assert!(matches!(bad_origin, Err(RenderError::BadOrigin { .. })));
    // A width × height that overflows 32 bits is a mismatch, not a panic.
    let huge = with_map(&|m| {
        m.width = u32::MAX;
        m.height = u32::MAX
    });
    assert!(matches!(huge, Err(RenderError::MapSizeMismatch { .. })));
}

#[test]
fn inconsistent_input_still_gives_valid_svg() {
    let mut request = alc_scenarios::fig1_loop();
    let mut response = plan(&request);
    let graph = request.graph.as_mut().unwrap();
    graph.keyframes[0].pose = Some(proto::keyframe::Pose::Planar(proto::Pose2D { x: f64::NAN, y: 1.0, yaw: 0.0 }));
    graph.keyframes[1].pose = None;
    graph.keyframes[2].pose = Some(proto::keyframe::Pose::Planar(proto::Pose2D { x: 1e300, y: -1e300, yaw: f64::NAN }));
    graph.keyframes[3].pose = Some(proto::keyframe::Pose::Spatial(proto::Pose3D {
        position: Some(proto::Vector3 { x: 2.0, y: f64::INFINITY, z: 0.0 }),
        orientation: None,
    }));
    graph.edges.push(proto::Edge { from_id: 999, to_id: 1, kind: 2, ..Default::default() });
    graph.edges.push(proto::Edge { from_id: 1, to_id: 5, kind: 77, ..Default::default() });
    graph.robot_keyframe_id = Some(123_456);
    let robot = graph.keyframes.last_mut().unwrap();
    robot.pose = Some(proto::keyframe::Pose::Planar(proto::Pose2D { x: 1.5, y: 4.0, yaw: f64::INFINITY }));
    request.lighthouses = vec![
        proto::Lighthouse { id: 7, keyframe_ids: vec![1, 2] },
        proto::Lighthouse { id: 8, keyframe_ids: vec![] },
        proto::Lighthouse { id: 9, keyframe_ids: (0..100).collect() },
    ];
    request.traversability = Some(proto::Traversability { occupied_threshold: Some(0), ..Default::default() });
    request.map.as_mut().unwrap().data[5] = 200;
    for (k, c) in response.candidates.iter_mut().enumerate() {
        match k % 4 {
            0 => c.reward = Some(f64::NAN),
            1 => c.representative_pose = Some(proto::Pose2D { x: f64::NEG_INFINITY, y: 0.0, yaw: 0.0 }),
            2 => c.status = 42,
            _ => c.graph_distance = f64::INFINITY,
        }
    }
    response.path.push(proto::Point2D { x: f64::NAN, y: 2.0 });
    response.statistics = Some(proto::PlanningStatistics { compute_seconds: f64::NAN, ..Default::default() });
    for max_side_px in [0, 1, u32::MAX] {
        let options = RenderOptions { max_side_px, title: None };
        let svg = render_svg(&request, &response, &options).expect("rendered");
        let doc = parse(&svg);
        assert_eq!(candidate_nodes(&doc).len(), response.candidates.len());
    }

    // A response with nothing in it, and a graph with nothing in it.
    let empty = proto::ComputeTargetRequest { graph: Some(Default::default()), ..request.clone() };
    let svg = render_svg(&empty, &Default::default(), &RenderOptions::default()).expect("rendered");
    let doc = parse(&svg);
    assert!(text_of(by_id(&doc, "key-numbers").unwrap()).contains("no outcome"));
    assert!(!by_id(&doc, "robot").unwrap().has_children());
}

#[test]
fn spatial_poses_and_a_rotated_map_are_drawn() {
    let mut request = alc_scenarios::fig1_loop();
    let graph = request.graph.as_mut().unwrap();
    for k in &mut graph.keyframes {
        let Some(proto::keyframe::Pose::Planar(p)) = k.pose else { unreachable!() };
        let (s, c) = (p.yaw / 2.0).sin_cos();
        k.pose = Some(proto::keyframe::Pose::Spatial(proto::Pose3D {
            position: Some(proto::Vector3 { x: p.x, y: p.y, z: 0.3 }),
            orientation: Some(proto::Quaternion { x: 0.0, y: 0.0, z: s, w: c }),
        }));
    }
    let response = plan(&request);
    request.map.as_mut().unwrap().origin = Some(proto::Pose2D { x: 1.0, y: -2.0, yaw: 0.3 });
    let svg = render_svg(&request, &response, &RenderOptions::default()).expect("rendered");
    let doc = parse(&svg);
    let dots = by_id(&doc, "keyframes").unwrap().first_element_child().unwrap();
    assert_eq!(dots.attribute("d").unwrap().matches('M').count(), request.graph.unwrap().keyframes.len());
    // The map's corner (0, 0) is drawn at the origin's pixel position.
    let [_, b, ..] = map_matrix(&doc);
    assert!(b < 0.0, "a counter-clockwise map rotation turns the grid's x axis up the page");
}

#[test]
fn text_is_escaped() {
    let request = alc_scenarios::fig1_loop();
    let response = plan(&request);
    let title = "a <b> & \"c\" 'd' \u{1}\u{7f} ]]> τ*";
    let options = RenderOptions { title: Some(title.to_owned()), ..Default::default() };
    let svg = render_svg(&request, &response, &options).expect("rendered");
    let doc = parse(&svg);
    let expected = title.replace('\u{1}', "");
    assert_eq!(text_of(doc.root_element().first_element_child().unwrap()), expected);
    let heading = doc.descendants().find(|n| has_class(n, "heading")).expect("a heading");
    assert_eq!(text_of(heading), expected);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, failure_persistence: None, ..ProptestConfig::default() })]

    /// Any grid bytes, sizes, resolutions and poses: an error or a valid
    /// document, never a panic.
    #[test]
    fn never_panics(
        width in 0u32..12,
        height in 0u32..12,
        extra in -1i32..2,
        resolution in prop_oneof![Just(0.0), Just(f64::NAN), -1.0..200.0f64],
        yaw in prop_oneof![Just(f64::NAN), -10.0..10.0f64],
        bytes in proptest::collection::vec(any::<u8>(), 0..200),
        poses in proptest::collection::vec((any::<f64>(), any::<f64>(), any::<u64>()), 0..8),
        path in proptest::collection::vec((any::<f64>(), any::<f64>()), 0..5),
    ) {
        let cells = (width * height) as i64 + i64::from(extra);
        let data: Vec<u8> = (0..cells.max(0) as usize).map(|k| bytes.get(k).copied().unwrap_or(0)).collect();
        let map = proto::OccupancyGrid { resolution, origin: Some(proto::Pose2D { x: 0.0, y: 0.0, yaw }), width, height, data };
        let keyframes = poses
            .iter()
            .map(|&(x, y, id)| proto::Keyframe { id: id % 4, pose: Some(proto::keyframe::Pose::Planar(proto::Pose2D { x, y, yaw })), view_score: x })
            .collect();
        let edges = (0..4).map(|k| proto::Edge { from_id: k, to_id: (k + 1) % 4, kind: (k % 3) as i32, ..Default::default() }).collect();
        let graph = proto::PoseGraph { keyframes, edges, robot_keyframe_id: Some(1) };
        let candidates: Vec<proto::Candidate> = poses
            .iter()
            .enumerate()
            .map(|(k, &(x, y, _))| proto::Candidate {
                index: k as u32,
                representative_pose: Some(proto::Pose2D { x, y, yaw }),
                reward: Some(y),
                status: k as i32 % 5,
                ..Default::default()
            })
            .collect();
        let response = proto::ComputeTargetResponse {
            outcome: candidates.first().cloned().map(Outcome::Target),
            candidates,
            path: path.iter().map(|&(x, y)| proto::Point2D { x, y }).collect(),
            ..Default::default()
        };
        let request = proto::ComputeTargetRequest { graph: Some(graph), map: Some(map), ..Default::default() };
        if let Ok(svg) = render_svg(&request, &response, &RenderOptions::default()) {
            parse(&svg);
        }
    }
}

/// `alc render --local` on the committed warehouse example: `.png` (or
/// `--format png` whatever the extension) writes a PNG of the SVG's size,
/// `.svg` an SVG; a bad `--format` is a usage error (exit 2).
#[test]
fn the_cli_writes_png_by_extension_or_flag() {
    let repo = |p: &str| Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").join(p).display().to_string();
    let dir = std::env::temp_dir().join(format!("alc-render-png-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let render = |out: &Path, more: &[&str]| {
        let mut args: Vec<String> = ["render", "--local", "--size", "500", "-o"].map(String::from).to_vec();
        args.push(out.display().to_string());
        for (flag, path) in [
            ("--graph", "examples/warehouse/run.g2o"),
            ("--map", "data/maps/warehouse.yaml"),
            ("--lighthouses", "examples/warehouse/lighthouses.txt"),
        ] {
            args.extend([flag.to_owned(), repo(path)]);
        }
        args.extend(more.iter().map(|s| s.to_string()));
        std::process::Command::new(env!("CARGO_BIN_EXE_alc")).args(args).output().unwrap()
    };
    let svg_path = dir.join("decision.svg");
    assert!(render(&svg_path, &[]).status.success());
    let svg = std::fs::read_to_string(&svg_path).unwrap();
    let doc = parse(&svg);
    let (width, height) = (number(&doc.root_element(), "width"), number(&doc.root_element(), "height"));
    for (name, more) in [("decision.png", &[][..]), ("decision.PNG", &[][..]), ("decision.out", &["--format", "png"][..])] {
        let out = render(&dir.join(name), more);
        assert!(out.status.success(), "{name}: {}", String::from_utf8_lossy(&out.stderr));
        let png = std::fs::read(dir.join(name)).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "{name}");
        let image = image::load_from_memory_with_format(&png, image::ImageFormat::Png).expect("decodes");
        assert_eq!((f64::from(image.width()), f64::from(image.height())), (width, height), "{name}");
    }
    // `--format svg` wins over a `.png` extension.
    assert!(render(&dir.join("forced.png"), &["--format", "svg"]).status.success());
    assert!(std::fs::read_to_string(dir.join("forced.png")).unwrap().starts_with("<?xml"));
    let bad = render(&dir.join("x.png"), &["--format", "gif"]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--format"));
    std::fs::remove_dir_all(&dir).unwrap();
}
