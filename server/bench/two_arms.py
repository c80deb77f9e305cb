"""Server time of a distance request for one arm of server/scenes/two_iiwa.toml: its own pairs only vs with the
other arm's cross pairs (in-process Service, msgpack; run from the worktree root)."""
import numpy as np, time, sys
from clearance.server.scene import load_scene
from clearance.server.engine import DistanceEngine
from clearance.server.service.handlers import Service
from clearance.proto.messages import DistanceRequest, DistanceReply
from clearance.proto import codec
s=load_scene('server/scenes/two_iiwa.toml'); e=DistanceEngine.of_scene(s)
svc=Service(e, scene_name='two_iiwa', scene=s); svc.warm_up(None)
rng=np.random.default_rng(0); lean=np.radians([0,70,0,-30,0,30,0])
svc.handle('distance','k',DistanceRequest(robot='right', q=lean).encode(),codec.MSGPACK)
own=tuple((p.a,p.b) for p in e.state.pairs if p.a.startswith('left_') and not p.b.startswith('right_'))
for label, pairs in (("single-arm (left's self + table pairs)", own), ("with the right arm's cross pairs", None)):
    ts=[]
    for i in range(400):
        q=np.clip(lean+rng.uniform(-0.4,0.4,7), -2.9, 2.9)
        t0=time.perf_counter()
        r=svc.handle('distance','k',DistanceRequest(robot='left', q=q, pairs=pairs).encode(),codec.MSGPACK, t0)
        ts.append(DistanceReply.decode(r.payload).server_s)
    ts=np.array(ts[50:])*1e3
    print(f"{label}: {len(DistanceReply.decode(r.payload).pairs)} pairs, server_s median {np.median(ts):.3f} ms, p99 {np.percentile(ts,99):.3f} ms")
