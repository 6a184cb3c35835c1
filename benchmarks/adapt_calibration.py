"""One `cider adapt` run on a GT-camera workspace with a chosen calibration weight and iteration count.

Copies bench/quality/SET/gt (made by benchmarks/quality.py), adapts, runs depth (D = 96) and fusion, and
prints (and appends to bench/calib/results.jsonl) the depth and cloud metrics plus the share of pixels with
confidence >= 0.8 and of near-black fused points: the two numbers that show confidence inflation.

    python benchmarks/adapt_calibration.py templeSparseRing 1.0 100
    python benchmarks/adapt_calibration.py templeSparseRing 0.0 100
"""
import json
import shutil
import sys
import time
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import numpy as np
from cider_pipeline import adapt, depth, fuse, evaluate, workspace as ws
from cider_pipeline.io.pfm import read_pfm
from cider_pipeline.io.ply import read_ply
DATA = Path(__file__).resolve().parents[2] / 'shared' / 'data'
S = {'templeSparseRing': (DATA / 'templeSparseRing', DATA / 'templeSparseRing' / 'templeSR_par.txt'),
     'dinoSparseRing': (DATA / 'dinoSparseRing', DATA / 'dinoSparseRing' / 'dinoSR_par.txt')}
name, calib, iters = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
images, gt = S[name]
out = Path(f'bench/calib/{name}_c{calib}_i{iters}')
if out.exists(): shutil.rmtree(out)
shutil.copytree(f'bench/quality/{name}/gt', out, ignore=shutil.ignore_patterns('depth', 'stereo', 'fused.ply', 'sfm'))
t = time.time()
a = adapt.main(out, iterations=iters, calibration_weight=calib, progress=False)
ta = time.time() - t
depth.main(out, num_depths=96, progress=False)
f = fuse.main(out, progress=False)
ref = Path(f'bench/quality/{name}/reference.npz')
de = evaluate.main_depth(out, gt, image_dir=images, progress=False, reference_cache=ref)
cl = evaluate.main_cloud(out / 'fused.ply', gt, workspace=out, image_dir=images, progress=False, reference_cache=ref)
c = np.concatenate([read_pfm(ws.depth_paths(out, v.index)['conf']).ravel() for v in ws.load_views(out)])
P, col, _ = read_ply(out / 'fused.ply')
r = {'set': name, 'calibration': calib, 'iterations': a['iterations'], 'kept': a['kept_original'], 'adapt_s': ta,
     'within_1': de['overall']['within_1pct'], 'within_0.5': de['overall']['within_0.5pct'],
     'conf_share_0.8': float((c >= 0.8).mean()), 'dark_share': float((col.max(1) < 40).mean()), 'points': len(P),
     'precision': cl['precision'], 'recall': cl['recall'], 'fscore': cl['fscore'], 'mean_acc': cl['mean_accuracy']}
print(json.dumps(r))
Path('bench/calib').mkdir(parents=True, exist_ok=True)
with open('bench/calib/results.jsonl', 'a') as fh: fh.write(json.dumps(r) + '\n')
