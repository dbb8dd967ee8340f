#!/usr/bin/env python3
"""Example Python client of the alc planning service (alc.v1.ActiveLoopClosure).

Sends the proto3 JSON requests in examples/requests/ (the files grpcurl sends)
to a running alc-server, calls ComputeTarget and ShouldTrigger, and prints a
summary, or with --json both responses as one JSON object.

The Python stubs are generated from proto/alc/v1/alc.proto at run time with
grpc_tools.protoc, into a temporary directory (or into --stubs-dir, reused
while the proto is unchanged), so nothing generated is committed.

Retries: a call that fails with UNAVAILABLE (server not up yet, connection
refused or reset) is tried again up to --retries times, waiting 0.25 s,
0.5 s, 1 s, 2 s, ... (doubling) in between. The service is stateless, so
repeating a call is safe. Every attempt has its own deadline of --timeout
seconds. Any other gRPC error ends the program at once.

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


def to_dict(message):
    """The message as proto3 JSON with proto field names, defaults included
    (so that e.g. candidate index 0 and trigger false are not left out)."""
    try:
        return json_format.MessageToDict(message, preserving_proto_field_name=True,
                                         always_print_fields_with_no_presence=True)
    except TypeError:  # protobuf < 5.26 names the option differently
        return json_format.MessageToDict(message, preserving_proto_field_name=True,
                                         including_default_value_fields=True)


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
    p.add_argument("--stubs-dir", type=Path,
                   help="generate the Python stubs here and reuse them (default: a temporary directory)")
    p.add_argument("--compression", choices=["gzip", "none"], default="gzip",
                   help="compression of the requests on the wire (default %(default)s; the server also "
                        "accepts zstd, which grpcio does not offer)")
    p.add_argument("--json", action="store_true",
                   help="print both responses as one JSON object (proto field names) instead of a summary")
    args = p.parse_args(argv)
    if not args.timeout > 0:
        p.error("--timeout must be > 0")
    if args.retries < 0:
        p.error("--retries must be >= 0")
    return args


def run(args, stubs_dir: Path) -> int:
    pb2, pb2_grpc = build_stubs(stubs_dir)
    compute_request = load_request(args.request, pb2.ComputeTargetRequest())
    trigger_request = load_request(args.trigger_request, pb2.ShouldTriggerRequest())
    metadata = [("authorization", f"Bearer {args.token}")] if args.token else None
    options = [("grpc.max_receive_message_length", MAX_MESSAGE_BYTES),
               ("grpc.max_send_message_length", MAX_MESSAGE_BYTES),
               # After a failed connect the channel waits before it tries
               # again (1 s and growing by default), and calls made while it
               # waits fail at once; keep that wait below our retry delays.
               ("grpc.initial_reconnect_backoff_ms", 100),
               ("grpc.min_reconnect_backoff_ms", 100),
               ("grpc.max_reconnect_backoff_ms", 1000)]
    call = dict(timeout=args.timeout, metadata=metadata, retries=args.retries)
    compression = grpc.Compression.Gzip if args.compression == "gzip" else grpc.Compression.NoCompression
    with grpc.insecure_channel(args.server, options=options, compression=compression) as channel:
        stub = pb2_grpc.ActiveLoopClosureStub(channel)
        name = "ComputeTarget"
        try:
            target = call_with_retry(stub.ComputeTarget, compute_request, name=name, **call)
            name = "ShouldTrigger"
            trigger = call_with_retry(stub.ShouldTrigger, trigger_request, name=name, **call)
        except grpc.RpcError as e:
            print(f"error: {name} on {args.server} failed: {e.code().name}: {e.details()}", file=sys.stderr)
            return 1
    if args.json:
        print(json.dumps({"compute_target": to_dict(target), "should_trigger": to_dict(trigger)}, indent=2))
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
