"""Print the shape guards of every Inductor FX-graph cache entry: python dump_guards.py $TORCHINDUCTOR_CACHE_DIR"""
import glob, pickle, sys
for p in sorted(glob.glob(f"{sys.argv[1]}/fxgraph/*/*/*")):
    try:
        print(p.split("/")[-2][:12], pickle.load(open(p, "rb")).guards_expr)
    except Exception as e:  # noqa: BLE001
        print(p, "unreadable:", e)
