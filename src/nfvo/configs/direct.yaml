# The direct keyframe window with the frontend at 640x480: every pose from the images themselves (a photometric
# window as DSO's, started from the frontend's motion), the frontend run on 640x480 footage at full size (its
# per-pair motion starts the window; the window's own point spacing and keyframe rule do not change with it).
# nfvo track SEQ --config direct --out traj.txt ; every key: docs/CONFIG.md
scale: direct
work_height: 480
