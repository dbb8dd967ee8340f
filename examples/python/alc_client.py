#!/usr/bin/env python3
"""Example Python client of the alc planning service (alc.v1.ActiveLoopClosure).

Sends the proto3 JSON requests in examples/requests/ (the files grpcurl sends)
to a running alc-server, calls ComputeTarget and ShouldTrigger, and prints a
summary, or with --json both responses as one JSON object.

The Python stubs are generated from proto/alc/v1/alc.proto at run time with
grpc_tools.protoc, into a temporary directory (or into --stubs-dir, reused
while the proto is unchanged), so nothing generated is committed.

References: once the server has answered on a map and a graph, a later
call whose map is the same sends only the map's digest (map_update with
just base_digest), and one whose graph is the same or grew (keyframes,
edges, lighthouses appended, keyframes moved) sends a graph_update instead
of the graph. A server that does not hold the referenced state (evicted,
restarted, another replica behind a balancer) answers FAILED_PRECONDITION
with a google.rpc.ErrorInfo of reason MAP_NOT_FOUND or GRAPH_NOT_FOUND, read
from the grpc-status-details-bin trailer; the client then sends the full
request once more. --repeat N makes each call N times, to see it;
--no-references sends every call in full.

Retries: a call that fails with UNAVAILABLE (server not up yet, connection
refused or reset) is tried again up to --retries times, waiting 0.25 s,
0.5 s, 1 s, 2 s, ... (doubling) in between. Both calls are idempotent, so
repeating one is safe. Every attempt has its own deadline of --timeout
seconds. Any other gRPC error (except a miss, above) ends the program at
once.

Exit status: 0 on success (also when the answer is "no target"), 1 on a gRPC
error, 2 on a bad option, an unreadable request file, a missing package or
a stub build error.

    python examples/python/alc_client.py --server localhost:50051
"""

import argparse
import hashlib
import importlib
import json
import sys
import tempfile
import time
from pathlib import Path

try:
    import grpc
    import grpc_tools
    from google.protobuf import json_format
    from grpc_tools import protoc
except ImportError as e:
    print(f"error: {e.name} is missing: pip install -r {Path(__file__).parent / 'requirements.txt'}", file=sys.stderr)
    sys.exit(2)

REPO_ROOT = Path(__file__).resolve().parents[2]
PROTO_ROOT = REPO_ROOT / "proto"
PROTO_FILE = "alc/v1/alc.proto"  # relative to PROTO_ROOT
DEFAULT_COMPUTE_REQUEST = REPO_ROOT / "examples/requests/compute_target.json"
DEFAULT_TRIGGER_REQUEST = REPO_ROOT / "examples/requests/should_trigger.json"
MAX_MESSAGE_BYTES = 64 * 1024 * 1024  # the server's limit (alc::server::MAX_MESSAGE_BYTES)
ERROR_DOMAIN = "alc.v1"  # google.rpc.ErrorInfo.domain of alc's errors
MISS_REASONS = ("MAP_NOT_FOUND", "GRAPH_NOT_FOUND")  # the server does not hold a referenced state
ROBOT_ID_HEADER = "x-robot-id"  # what a balancer with affinity hashes on (docker/envoy.yaml)


class UsageError(Exception):
    """A problem with the inputs (exit status 2), not with the call."""


def build_stubs(out_dir: Path):
    """Generates alc_pb2 / alc_pb2_grpc into out_dir and imports them.

    A stamp file records the proto's hash and the grpcio-tools version, so a
    reused --stubs-dir is regenerated only when either changed.
    """
    proto_path = PROTO_ROOT / PROTO_FILE
    try:
        proto_bytes = proto_path.read_bytes()
    except OSError as e:
        raise UsageError(f"cannot read the proto {proto_path}: {e}") from e
    tools_version = importlib.import_module("grpc_tools.grpc_version").VERSION
    stamp = f"{hashlib.sha256(proto_bytes).hexdigest()} grpcio-tools {tools_version}\n"
    stamp_file = out_dir / "alc-stubs.stamp"
    if not (stamp_file.is_file() and stamp_file.read_text() == stamp):
        out_dir.mkdir(parents=True, exist_ok=True)
        well_known = Path(grpc_tools.__file__).parent / "_proto"  # google/protobuf/*.proto
        status = protoc.main([
            "grpc_tools.protoc",
            f"-I{PROTO_ROOT}",
            f"-I{well_known}",
            f"--python_out={out_dir}",
            f"--grpc_python_out={out_dir}",
            PROTO_FILE,
        ])
        if status != 0:
            raise UsageError(f"protoc failed on {proto_path} (status {status}); see its message above")
        stamp_file.write_text(stamp)
    sys.path.insert(0, str(out_dir))
    pb2 = importlib.import_module("alc.v1.alc_pb2")
    pb2_grpc = importlib.import_module("alc.v1.alc_pb2_grpc")
    return pb2, pb2_grpc


def load_request(path: Path, message):
    """Parses a proto3 JSON file into `message` (an empty request)."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise UsageError(f"cannot read {path}: {e}") from e
    try:
        return json_format.Parse(text, message)
    except json_format.ParseError as e:
        raise UsageError(f"{path} is not a valid {message.DESCRIPTOR.full_name}: {e}") from e


def call_with_retry(method, request, *, name, timeout, metadata, retries):
    """Calls `method`, retrying UNAVAILABLE with exponential backoff."""
    delay = 0.25
    for attempt in range(retries + 1):
        try:
            return method(request, timeout=timeout, metadata=metadata)
        except grpc.RpcError as e:
            if e.code() != grpc.StatusCode.UNAVAILABLE or attempt == retries:
                raise
            print(f"{name}: UNAVAILABLE ({e.details()}); retry {attempt + 1}/{retries} in {delay:g} s",
                  file=sys.stderr)
            time.sleep(delay)
            delay *= 2


_RPC_STATUS = None


def rpc_status_classes():
    """google.rpc.Status and google.rpc.ErrorInfo, as message classes.

    Built from a descriptor here, in a pool of their own, so that no
    googleapis package is needed. They are wire-compatible with the real
    ones: Status {int32 code = 1; string message = 2; repeated Any details
    = 3}, Any {string type_url = 1; bytes value = 2}, ErrorInfo {string
    reason = 1; string domain = 2; map<string, string> metadata = 3}.
    """
    global _RPC_STATUS
    if _RPC_STATUS is None:
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
        F = descriptor_pb2.FieldDescriptorProto
        file = descriptor_pb2.FileDescriptorProto(name="alc_client_rpc_status.proto", package="alc_client.rpc",
                                                  syntax="proto3")

        def message(name, *fields, parent=None):
            m = (parent.nested_type if parent else file.message_type).add(name=name)
            for number, (field, kind, label, type_name) in enumerate(fields, start=1):
                m.field.add(name=field, number=number, type=kind, label=label, type_name=type_name)
            return m

        single, repeated = F.LABEL_OPTIONAL, F.LABEL_REPEATED
        message("Any", ("type_url", F.TYPE_STRING, single, None), ("value", F.TYPE_BYTES, single, None))
        message("Status", ("code", F.TYPE_INT32, single, None), ("message", F.TYPE_STRING, single, None),
                ("details", F.TYPE_MESSAGE, repeated, ".alc_client.rpc.Any"))
        info = message("ErrorInfo", ("reason", F.TYPE_STRING, single, None), ("domain", F.TYPE_STRING, single, None),
                       ("metadata", F.TYPE_MESSAGE, repeated, ".alc_client.rpc.ErrorInfo.MetadataEntry"))
        entry = message("MetadataEntry", ("key", F.TYPE_STRING, single, None),
                        ("value", F.TYPE_STRING, single, None), parent=info)
        entry.options.map_entry = True
        pool = descriptor_pool.DescriptorPool()
        pool.Add(file)
        _RPC_STATUS = tuple(message_factory.GetMessageClass(pool.FindMessageTypeByName(f"alc_client.rpc.{n}"))
                            for n in ("Status", "ErrorInfo"))
    return _RPC_STATUS


def error_info(error: grpc.RpcError):
    """The google.rpc.ErrorInfo of alc's domain in a failed call's status
    details (the grpc-status-details-bin trailer), or None."""
    try:
        trailers = error.trailing_metadata() or ()
    except AttributeError:
        return None
    for key, value in trailers:
        if key != "grpc-status-details-bin":
            continue
        status_class, info_class = rpc_status_classes()
        try:
            status = status_class.FromString(value)
            for detail in status.details:
                if detail.type_url.rsplit("/", 1)[-1] == "google.rpc.ErrorInfo":
                    info = info_class.FromString(detail.value)
                    if info.domain == ERROR_DOMAIN:
                        return info
        except Exception:  # undecodable details: as if there were none
            return None
    return None


def describe_error(error: grpc.RpcError) -> str:
    """`CODE: message`, with the ErrorInfo reason when there is one."""
    info = error_info(error)
    reason = f" [{info.reason}]" if info is not None else ""
    return f"{error.code().name}: {error.details()}{reason}"


def miss_reason(error: grpc.RpcError) -> str | None:
    """The reason when the server refused for want of a referenced state."""
    if error.code() != grpc.StatusCode.FAILED_PRECONDITION:
        return None
    info = error_info(error)
    return info.reason if info is not None and info.reason in MISS_REASONS else None


def prefix_of(old, new, same=lambda a, b: a == b) -> bool:
    """Whether the repeated field `old` is a prefix of `new`."""
    return len(old) <= len(new) and all(same(a, b) for a, b in zip(old, new))


class References:
    """The map and the graph (with lighthouses) the server last answered
    on, as sent, with the digests of its answer: what a later request may
    refer to instead of sending them again."""

    def __init__(self, enabled=True):
        self.enabled = enabled
        self.forget()

    def forget(self):
        self.map, self.map_digest = None, ""
        self.graph, self.lighthouses, self.graph_digest = None, [], ""

    def request(self, full):
        """A copy of the full request `full` with its map sent by reference
        when it is the held map, and its graph as an update of the held
        graph when it only grew or moved keyframes; and the parts sent by
        reference ("map", "graph")."""
        request = type(full)()
        request.CopyFrom(full)
        parts = []
        if not self.enabled:
            return request, parts
        if self.map_digest and full.HasField("map") and not full.HasField("map_update") and full.map == self.map:
            request.ClearField("map")
            request.map_update.base_digest = self.map_digest  # no resize, no patches: the map itself
            parts.append("map")
        if self.graph_digest and full.HasField("graph") and not full.HasField("graph_update"):
            old, new = self.graph, full.graph
            if (new.HasField("robot_keyframe_id")
                    and prefix_of(old.keyframes, new.keyframes, lambda a, b: a.id == b.id)
                    and prefix_of(old.edges, new.edges)
                    and prefix_of(self.lighthouses, full.lighthouses)):
                update = request.graph_update
                update.base_digest = self.graph_digest
                update.updated_keyframes.extend(b for a, b in zip(old.keyframes, new.keyframes) if a != b)
                update.added_keyframes.extend(new.keyframes[len(old.keyframes):])
                update.added_edges.extend(new.edges[len(old.edges):])
                update.added_lighthouses.extend(full.lighthouses[len(self.lighthouses):])
                update.robot_keyframe_id = new.robot_keyframe_id
                request.ClearField("graph")
                request.ClearField("lighthouses")
                parts.append("graph")
        return request, parts

    def answered(self, full, map_digest, graph_digest):
        """Holds the state of `full`, which the server answered on with
        these digests (an empty digest: a server that keeps nothing)."""
        if not self.enabled:
            return
        if full.HasField("map") and map_digest:
            self.map, self.map_digest = type(full.map)(), map_digest
            self.map.CopyFrom(full.map)
        else:
            self.map, self.map_digest = None, ""
        if full.HasField("graph") and graph_digest:
            self.graph, self.graph_digest = type(full.graph)(), graph_digest
            self.graph.CopyFrom(full.graph)
            self.lighthouses = list(full.lighthouses)
        else:
            self.graph, self.lighthouses, self.graph_digest = None, [], ""


def call_by_reference(method, full, held: References, digests, *, name, call):
    """Calls `method` with `full` sent by reference to what `held` holds
    where it can be; on a miss (FAILED_PRECONDITION, MAP_NOT_FOUND or
    GRAPH_NOT_FOUND) sends `full` once more, in full. `digests(response)`
    gives the response's (map_digest, graph_digest). Returns the response
    and a record of the call: the parts sent by reference, the encoded
    bytes sent (before compression), and the miss and resend if any."""
    request, parts = held.request(full)
    record = {"rpc": name, "byReference": parts, "bytesSent": request.ByteSize(), "miss": None,
              "resentBytes": None}
    try:
        response = call_with_retry(method, request, name=name, **call)
    except grpc.RpcError as e:
        reason = miss_reason(e)
        if not parts or reason is None:
            raise
        held.forget()
        record["miss"], record["resentBytes"] = reason, full.ByteSize()
        response = call_with_retry(method, full, name=name, **call)
    held.answered(full, *digests(response))
    return response, record


def describe_call(record, number, total) -> str:
    """One line on what a call sent."""
    parts = record["byReference"]
    what = ", ".join(f"{part} {'by reference' if part in parts else 'in full'}" for part in ("map", "graph"))
    line = f"{record['rpc']} call {number}/{total}: {record['bytesSent']} bytes sent ({what})"
    if record["miss"]:
        line += f"; {record['miss']}: resent in full, {record['resentBytes']} bytes"
    return line


def to_dict(message):
    """The message as `alc --json` prints it: canonical proto3 JSON
    (lowerCamelCase names, as grpcurl prints them), with every field without
    presence included also at its default (so that e.g. candidate index 0
    and trigger false are not left out; unset `optional` fields stay out)."""
    try:
        return json_format.MessageToDict(message, always_print_fields_with_no_presence=True)
    except TypeError:  # protobuf < 5.26 names the option differently
        return json_format.MessageToDict(message, including_default_value_fields=True)


def optional(message, field, fmt="{:.3f}", unit=""):
    """A proto3 `optional` field formatted, or "unset"."""
    return fmt.format(getattr(message, field)) + unit if message.HasField(field) else "unset"


def print_summary(pb2, compute_path, target_response, trigger_path, trigger_response):
    r = target_response
    print(f"ComputeTarget  ({compute_path})")
    if r.WhichOneof("outcome") == "target":
        t = r.target
        print(f"  target candidate          #{t.index} of {len(r.candidates)}")
        print(f"  representative keyframe   {t.representative_keyframe_id}")
        print(f"  l_M   map distance        {optional(t, 'map_distance', unit=' m')}")
        print(f"  P_LC  closure probability {optional(t, 'loop_closure_probability')}")
        print(f"  ΔU    uncertainty red.    {optional(t, 'uncertainty_reduction')}")
        print(f"  R     reward              {optional(t, 'reward')}")
    else:
        reason = pb2.NoTargetReason.Name(r.no_target_reason)
        print(f"  no target: {reason} ({len(r.candidates)} candidates)")
    print(f"  A* calls                  {r.statistics.astar_calls}")
    print(f"  planning time             {r.statistics.compute_seconds * 1e3:.1f} ms")

    s = trigger_response
    print(f"ShouldTrigger  ({trigger_path})")
    print(f"  trigger                   {'yes' if s.trigger else 'no'}")
    print(f"  threshold                 {s.threshold:.3f}")
    print(f"  ΔU    uncertainty red.    {optional(s, 'uncertainty_reduction')}")


def parse_args(argv):
    p = argparse.ArgumentParser(
        description="Call ComputeTarget and ShouldTrigger on an alc-server and print the answers.")
    p.add_argument("--server", default="localhost:50051", help="host:port of the server (default %(default)s)")
    p.add_argument("--request", type=Path, default=DEFAULT_COMPUTE_REQUEST,
                   help="proto3 JSON ComputeTargetRequest (default examples/requests/compute_target.json "
                        "in the repository)")
    p.add_argument("--trigger-request", type=Path, default=DEFAULT_TRIGGER_REQUEST,
                   help="proto3 JSON ShouldTriggerRequest (default examples/requests/should_trigger.json "
                        "in the repository)")
    p.add_argument("--timeout", type=float, default=30.0,
                   help="deadline of each call attempt, seconds (default %(default)g)")
    p.add_argument("--retries", type=int, default=4,
                   help="retries of a call that fails with UNAVAILABLE, with backoff 0.25 s, 0.5 s, ... "
                        "(default %(default)d)")
    p.add_argument("--token", help="bearer token, sent as `authorization: Bearer TOKEN` metadata")
    p.add_argument("--robot-id",
                   help=f"sent as `{ROBOT_ID_HEADER}: ID` metadata, for a balancer that keeps each robot on the "
                        "replica holding its state (docker/envoy.yaml)")
    p.add_argument("--repeat", type=int, default=1,
                   help="make each call N times, the later ones by reference to the state the server answered "
                        "on, and print the bytes each sent (default %(default)d)")
    p.add_argument("--no-references", dest="references", action="store_false",
                   help="send every call in full, never by reference")
    p.add_argument("--stubs-dir", type=Path,
                   help="generate the Python stubs here and reuse them (default: a temporary directory)")
    p.add_argument("--compression", choices=["gzip", "none"], default="gzip",
                   help="compression of the requests on the wire (default %(default)s; the server also "
                        "accepts zstd, which grpcio does not offer)")
    p.add_argument("--json", action="store_true",
                   help="print both responses as one JSON object instead of a summary: computeTarget and "
                        "shouldTrigger as `alc --json` prints them (lowerCamelCase proto3 JSON, fields without "
                        "presence also at their defaults), and calls")
    args = p.parse_args(argv)
    if not args.timeout > 0:
        p.error("--timeout must be > 0")
    if args.retries < 0:
        p.error("--retries must be >= 0")
    if args.repeat < 1:
        p.error("--repeat must be >= 1")
    return args


def run(args, stubs_dir: Path) -> int:
    pb2, pb2_grpc = build_stubs(stubs_dir)
    compute_request = load_request(args.request, pb2.ComputeTargetRequest())
    trigger_request = load_request(args.trigger_request, pb2.ShouldTriggerRequest())
    metadata = []
    if args.token:
        metadata.append(("authorization", f"Bearer {args.token}"))
    if args.robot_id:
        metadata.append((ROBOT_ID_HEADER, args.robot_id))
    options = [("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
               ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
               # After a failed connect the channel waits before it tries
               # again (1 s and growing by default), and calls made while it
               # waits fail at once; keep that wait below our retry delays.
               ("grpc.initial_reconnect_backoff_ms", 100),
               ("grpc.min_reconnect_backoff_ms", 100),
               ("grpc.max_reconnect_backoff_ms", 1000)]
    call = dict(timeout=args.timeout, metadata=metadata or None, retries=args.retries)
    compression = grpc.Compression.Gzip if args.compression == "gzip" else grpc.Compression.NoCompression
    # One held state for both calls: ShouldTrigger on the map and graph
    # ComputeTarget just sent refers to them.
    held = References(enabled=args.references)
    calls = []
    with grpc.insecure_channel(args.server, options=options, compression=compression) as channel:
        stub = pb2_grpc.ActiveLoopClosureStub(channel)
        rpcs = [("ComputeTarget", stub.ComputeTarget, compute_request, lambda r: (r.map_digest, r.graph_digest)),
                ("ShouldTrigger", stub.ShouldTrigger, trigger_request,
                 lambda r: (r.plan.map_digest, r.plan.graph_digest))]
        responses = {}
        try:
            for number in range(1, args.repeat + 1):
                for name, method, request, digests in rpcs:
                    responses[name], record = call_by_reference(method, request, held, digests, name=name, call=call)
                    record["call"] = number
                    calls.append(record)
                    if not args.json:
                        print(describe_call(record, number, args.repeat), flush=True)
        except grpc.RpcError as e:
            print(f"error: {name} on {args.server} failed: {describe_error(e)}", file=sys.stderr)
            return 1
    target, trigger = responses["ComputeTarget"], responses["ShouldTrigger"]
    if args.json:
        print(json.dumps({"computeTarget": to_dict(target), "shouldTrigger": to_dict(trigger), "calls": calls},
                         indent=2))
    else:
        print_summary(pb2, args.request, target, args.trigger_request, trigger)
    return 0


def main(argv=None) -> int:
    args = parse_args(argv)
    sys.stdout.reconfigure(errors="replace")  # "ΔU" on a terminal that cannot show it
    try:
        if args.stubs_dir is not None:
            return run(args, args.stubs_dir)
        with tempfile.TemporaryDirectory(prefix="alc-stubs-") as tmp:
            return run(args, Path(tmp))
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
