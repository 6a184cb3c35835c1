"""fountain-P11 as a video (each photo held 3 frames, MJPEG, 10 fps): `cider sfm` on the clip,
then `cider eval poses` against the GT cameras renamed to the frames chosen.

    python benchmarks/sfm_video_clip.py      # writes bench/sfm_reg/fountain.avi and bench/sfm_reg/fountain-P11/video
"""
import json
import shutil
import sys
import time
from pathlib import Path

import cv2

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from cider_pipeline import evaluate, sfm  # noqa: E402

data = Path('/work/shared/data/fountain-P11')
photos = sorted((data / 'images').glob('*.jpg'))
out = Path('bench/sfm_reg/fountain-P11/video')
clip = Path('bench/sfm_reg/fountain.avi')
if not clip.exists():
    h, w = cv2.imread(str(photos[0])).shape[:2]
    vw = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*'MJPG'), 10.0, (w, h))
    for p in photos:
        img = cv2.imread(str(p))
        for _ in range(3):
            vw.write(img)
    vw.release()
t = time.perf_counter()
s = sfm.main(clip, out, overwrite=True, progress=False)
sec = time.perf_counter() - t
gt = out.parent / 'video_gt'
shutil.rmtree(gt, ignore_errors=True); gt.mkdir()
for f in s['video']['frames']:
    src = data / 'gt_dense_cameras' / (photos[f['index'] // 3].name + '.camera')
    shutil.copy(src, gt / (f['name'] + '.camera'))
p = evaluate.main_poses(out, gt, image_dir=out / 'sfm' / 'frames')
print(json.dumps({'set': 'fountain-P11 clip', 'seconds': round(sec, 1), 'frames': [f['index'] for f in s['video']['frames']],
                  'registered': s['registered'], 'images': s['images'], 'passes': s['passes'],
                  'rotation_error_deg': p['rotation_error_deg'], 'center_error_rel': p['center_error_rel']}))
