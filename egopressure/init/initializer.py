"""Automatic hand pose initialization (the `init` stage's algorithm (paper, "Automatic hand
pose initialization").

Per timeline frame and static view (`egopressure.io.frames.SequenceFrames`):

1. hand box: from the rig (colour + depth keying, `egopressure.init.boxes`) or
   from a detector ONNX model when `InitConfig.detector` is set;
2. hand pose regressor (HaMeR-style, `egopressure.init.hamer`) on the square
   crop around the box (`crop_scale` x its longer side; left hands mirrored):
   MANO orientation, articulation, betas and the camera-frame translation from
   the weak-perspective camera and the real intrinsics; its 21 keypoints;
   - backend "mediapipe": MediaPipe's hand landmarks instead
     (`egopressure.init.mediapipe`), no per-view MANO parameters;
3. the root (wrist) joint is triangulated over every view with a detection
   (DLT + Cauchy reweighting, views rejected by reprojection residual,
   `egopressure.init.triangulation`): this resolves the per-view scale;
4. segmenter (SAM-style, `egopressure.init.sam`) prompted with the box and the
   projected triangulated root. With `segment_in_crop` (default) the
   segmenter sees the square crop around the box rather than the whole frame,
   so the hand fills its encoder input; the mask is pasted back into the
   frame pixel for pixel. Left hands are mirrored for the segmenter as for the
   regressor (harmless for SAM, the built-in model is trained on right-hand
   crops). With `mask_depth_support` (default) the mask keeps only pixels that
   a depth measurement above the pad lands on (the segmenter spills onto the
   pad), and with `mask_refine` it is sharpened by GrabCut on the view's
   colours (`egopressure.init.mask_refine`). With `refine_box_from_mask`
   the box is replaced by the mask's box and the regressor runs once more on
   the tighter crop;
5. all 21 keypoints are triangulated the same way; a view's confidence is its
   mask score times the agreement of its keypoints with the triangulated ones;
   orientation and articulation come from the most confident used view
   (paper: "based on the output of a single camera view"), betas are the
   median over the sequence's used views, and the translation puts the root
   on the triangulated root;
6. optionally (`keypoint_refine`, default on) pose and translation are refined
   by a least-squares MANO fit to the triangulated keypoints of all views
   (`egopressure.init.keypoint_fit`; the MediaPipe backend always does this);
7. with `depth_refine` (default) the hand is fitted to the depth of the used
   views (with `depth_all_views`, of every view with a kept mask;
   `egopressure.init.depth_fit`): their depth pixels inside the masks
   form one world point cloud per frame; the hand of step 6 and each used
   view's regressor pose are moved rigidly onto it (ICP about the wrist) and
   the pose that explains the points best is kept (multi-view consistency of
   the orientation); with `depth_articulated` (default) articulation (PCA),
   orientation and translation are then fitted to the points and the masks of
   those views, from the best rigid fit and (`depth_neutral_start`) from
   the same fit with the neutral articulation, keeping the lower cost; the
   pose stage's self-intersection penalty (`depth_intersection_weight`)
   keeps fingers that the masks and depth say little about (a hand pressed
   flat on the pad) from being fitted through each other.
   `root` is the fitted wrist: the per-view 2D wrists of a small regressor
   are centimetres off, the depth is not. Frames with fewer
   than `depth_min_points` points keep steps 3-6.

A view without a hand, or rejected as an outlier, is recorded (NaN box, not
in `views_used`) and left out of the triangulation; `mask_views` are the
views whose mask passed `min_mask_score`, whatever the triangulation said
(the fitting stages fit those: a view whose regressor keypoints are off
still has a good mask and depth). A frame whose root was triangulated from
fewer than 2 views (`views_used`) is flagged (bit 0 of `flags`), never
dropped; the fitting stages decide on their own view set (their
`min_views` over `mask_views`), so this flag is init's QA, not a gate.

On a β-calibration sequence only the frames the calibration fits are
initialized: timeline frames t with t % `calibration_frame_stride` == 0
(`CalibrationConfig.frame_stride` must be a multiple; nothing else reads
init there). The others are written empty (no boxes, masks 0, NaN
translation) and flagged (bit 1 of `flags`). On the demo session this halves
the calibration sequence's init, the start of the session's critical path
(init -> calibration -> every other sequence's pose).

`Initializer.run` computes every frame of a sequence from its frames
(`SequenceFrames`) into a writer's file; the stage (`egopressure.stages.init`)
opens the store around it, and its config is `egopressure.init.config`.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from egopressure.assets import file_digest
from egopressure.init.config import InitConfig, resolved_models
from egopressure.io.store import StageWriter
from egopressure.progress import NULL_PROGRESS, Progress
from egopressure.rig.camera import STATIC_TOKENS, project_points, undistort_pixels
from egopressure.timing import Timer

FLAG_FEW_VIEWS = 1
"""`flags` bit 0: the root was triangulated from fewer than 2 views (`views_used`)."""
FLAG_SKIPPED = 2
"""`flags` bit 1: a calibration sequence's frame off `calibration_frame_stride`, not initialized."""


@dataclass
class ViewResult:
    """What one static view gave at one frame (image pixels, camera frame)."""

    box: np.ndarray
    window: object
    keypoints_2d: np.ndarray
    estimate: object | None = None
    mask: np.ndarray | None = None
    mask_score: float = np.nan


class Initializer:
    """The per-frame init computation with its loaded models (usable without a store)."""

    def __init__(self, cfg: InitConfig):
        from egopressure.init.boxes import DetectorBoxes, KeyingParams
        from egopressure.init.sam import SamSegmenter

        self.cfg = cfg
        files = resolved_models(cfg)
        for role, p in files.items():
            if not p.is_file() and not role.startswith("hand_model"):  # the hand loader names a missing MANO file
                hint = " (run `make models`)" if role == "landmarks" else ""
                raise FileNotFoundError(f"assets.models.{role}: model file {p} not found{hint}")
        self.segmenter = SamSegmenter(files["segmenter_encoder"], files["segmenter_decoder"],
                                      cfg.segmenter_input_size, cfg.threads)
        self.regressor = None
        self.landmarks = None
        if cfg.backend == "mediapipe":
            from egopressure.init.mediapipe import HandLandmarker

            self.landmarks = HandLandmarker(files["landmarks"], cfg.threads)
        else:
            from egopressure.init.hamer import HandRegressor

            self.regressor = HandRegressor(files["regressor"], cfg.threads, cfg.regressor_outputs)
        self.detector = DetectorBoxes(files["detector"], cfg.detector_min_score, cfg.threads) \
            if "detector" in files else None
        self.keying = KeyingParams(min_height_m=cfg.keying_min_height_m, green_margin=cfg.keying_green_margin,
                                   dark_red=cfg.keying_dark_red)
        self._models: dict[str, object] = {}
        self.timer = Timer()
        """Seconds per phase of the last `run` (keying, regressor, segmenter, grabcut, clouds, keypoint_fit,
        depth_rigid, depth_articulated, collisions): the stage's `seconds_<phase>` metrics."""

    def hand_model(self, side: str):
        """The MANO-format HandModel the parameters refer to."""
        if side not in self._models:
            from egopressure.hand.loader import load_hand_model

            self._models[side] = load_hand_model(self.cfg.assets.hand_model, side)
        return self._models[side]

    # -- one view ---------------------------------------------------------------------
    def box(self, bgr: np.ndarray, depth_mm: np.ndarray | None, calib, keyed: np.ndarray | None = None
            ) -> np.ndarray | None:
        """Hand box (4,) of one view: detector, else rig keying on the raw depth (Hd, Wd) uint16 mm
        (`keyed`: its keying mask when already computed)."""
        from egopressure.init.boxes import hand_box_of_keying, keying_mask

        if self.detector is not None:
            b = self.detector(bgr)
        elif depth_mm is None:
            return None
        else:
            if keyed is None:
                keyed = keying_mask(bgr, depth_mm, calib, self.keying)
            b = hand_box_of_keying(keyed, self.keying)
        if b is None or max(b[2] - b[0], b[3] - b[1]) < self.cfg.min_box_px:
            return None
        return b

    def estimate(self, bgr: np.ndarray, box: np.ndarray, side: str, calib) -> ViewResult:
        from egopressure.init.crops import CropWindow

        win = CropWindow.around_box(box, self.cfg.crop_scale)
        c = calib.color
        with self.timer.phase("regressor"):
            if self.regressor is not None:
                est = self.regressor.predict(bgr, win, side, c.fx, c.fy, c.cx, c.cy)
                return ViewResult(box, win, est.keypoints_2d, est)
            kp = self.landmarks.predict(bgr, win)
        return ViewResult(box, win, kp.keypoints_2d, None)

    def segment(self, bgr: np.ndarray, view: ViewResult, root_uv: np.ndarray | None, side: str) -> None:
        """Fill `view.mask` (H, W) bool and `view.mask_score`."""
        pts = None if root_uv is None or not np.all(np.isfinite(root_uv)) else np.asarray(root_uv)[None]
        labels = None if pts is None else np.ones(1)
        H, W = bgr.shape[:2]
        if not self.cfg.segment_in_crop:
            with self.timer.phase("segmenter"):
                r = self.segmenter.segment(bgr, view.box, pts, labels)
            view.mask, view.mask_score = r.mask, r.score
            return
        win = view.window
        crop = win.extract(bgr)
        o = np.array([win.x0, win.y0], np.float64)
        box = view.box.astype(np.float64).copy()
        box = np.concatenate([box[:2] - o, box[2:] - o])
        p = None if pts is None else pts - o
        flip = side == "left"
        if flip:
            S = win.side
            crop = np.ascontiguousarray(crop[:, ::-1])
            box = np.array([S - 1 - box[2], box[1], S - 1 - box[0], box[3]])
            if p is not None:
                p = np.stack([S - 1 - p[:, 0], p[:, 1]], -1)
        with self.timer.phase("segmenter"):
            r = self.segmenter.segment(crop, box, p, labels)
        m = r.mask[:, ::-1] if flip else r.mask
        view.mask = win.paste(np.ascontiguousarray(m), (H, W), False)
        view.mask_score = r.score

    # -- the sequence ----------------------------------------------------------------------
    def run(self, frames, out: StageWriter, progress: Progress = NULL_PROGRESS) -> None:
        """Initialize every frame of `frames` (a SequenceFrames) into `out`'s file.

        The views of a frame, the frames' rigid depth fits and the articulated fit's starts are
        independent: with more than one torch thread (the task's share of the cores) they run in a
        thread pool of that size (ONNX, OpenCV, k-d trees, torch and most of numpy release the
        GIL). The output does not depend on it: each item's work is a pure function of its
        inputs, collected in order."""
        import torch

        workers = min(torch.get_num_threads(), len(STATIC_TOKENS))
        if workers > 1:
            with ThreadPoolExecutor(workers, thread_name_prefix="init") as pool:
                return self._run(frames, out, progress, pool.map)
        return self._run(frames, out, progress, map)

    def _run(self, frames, out: StageWriter, progress: Progress, pool_map) -> None:
        import torch

        from egopressure.hand.lbs import HandLayer
        from egopressure.hand.pca import articulation_to_pca
        from egopressure.init.boxes import box_of_mask, keying_and_support, keying_colour
        from egopressure.init.depth_fit import hand_cloud, hand_points_world
        from egopressure.init.keypoint_fit import fit_mano_to_keypoints
        from egopressure.init.mask_refine import grabcut_refine
        from egopressure.init.triangulation import projection_matrix, triangulate_robust

        cfg = self.cfg
        side = frames.meta.hand_side
        calib = frames.calibration
        cams = [calib[t] for t in STATIC_TOKENS]
        sizes = {(c.color.height, c.color.width) for c in cams}
        if len(sizes) != 1:
            raise ValueError(f"init: static colour cameras differ in size {sorted(sizes)}; masks need one size")
        H, W = sizes.pop()
        T, V = len(frames), len(STATIC_TOKENS)
        model = self.hand_model(side)
        layer = HandLayer(model)
        P = np.stack([projection_matrix(c.color.K, c.R, c.T) for c in cams])
        f = out.h5
        masks = f.create_dataset("masks", shape=(T, V, H, W), dtype=np.uint8, chunks=(1, 1, H, W),
                                 compression="gzip", compression_opts=4, shuffle=True)
        boxes = np.full((T, V, 4), np.nan, np.float32)
        mask_score = np.full((T, V), np.nan, np.float32)
        view_pose = np.full((T, V, 48), np.nan, np.float32)
        view_betas = np.full((T, V, 10), np.nan, np.float32)
        view_kp = np.full((T, V, 21, 2), np.nan, np.float32)
        view_conf = np.zeros((T, V), np.float32)
        root_res = np.full((T, V), np.nan, np.float32)
        views_used = np.zeros((T, V), bool)
        depth_views = np.zeros((T, V), bool)
        mask_views = np.zeros((T, V), bool)
        has_detection = np.zeros((T, V), bool)
        root = np.full((T, 3), np.nan)
        kp3 = np.full((T, 21, 3), np.nan)
        kp3_views = np.zeros((T, 21), np.int16)
        chosen = np.full(T, -1, np.int16)
        clouds: list = [None] * T
        stride = cfg.calibration_frame_stride if frames.meta.is_calibration else 1
        skipped = np.arange(T) % stride != 0
        self.timer = timer = Timer()
        t_start = time.perf_counter()
        for t in range(T):
            if skipped[t]:
                progress.advance("init frames", t + 1, T)
                continue
            views: dict[int, ViewResult] = {}
            imgs: dict[int, np.ndarray] = {}
            depths: dict[int, np.ndarray] = {}
            keyed: dict[int, np.ndarray] = {}
            for v, tok in enumerate(STATIC_TOKENS):  # reads in this thread; the views' work in the pool
                bgr = frames.color(t, tok)
                if bgr is None:
                    continue
                imgs[v] = bgr
                depth = frames.depth(t, tok) if (self.detector is None or cfg.depth_refine or
                                                 cfg.mask_depth_support) else None
                if depth is not None:
                    depths[v] = depth

            def detect(v):
                """Keying (and the depth support mask), box and regressor of view v."""
                bgr, depth, cam = imgs[v], depths.get(v), cams[v]
                box_keyed = support = None
                if depth is not None and (self.detector is None or cfg.mask_depth_support):
                    with timer.phase("keying"):
                        box_keyed, support = keying_and_support(bgr, depth, cam, self.keying,
                                                                cfg.mask_support_grow_px)
                with timer.phase("keying"):
                    b = self.box(bgr, depth, cam, box_keyed)
                return support, None if b is None else self.estimate(bgr, b, side, cam)

            for v, (support, view) in zip(list(imgs), pool_map(detect, list(imgs))):
                if support is not None:
                    keyed[v] = support
                if view is not None:
                    views[v] = view
            imgs = {v: imgs[v] for v in views}
            has_detection[t, list(views)] = True
            tri = self._triangulate_root(views, cams, P)
            root_uv = {v: project_points(tri.point[None], c.R, c.T, c.color)[0] if tri.ok else
                       views[v].keypoints_2d[0] for v, c in enumerate(cams) if v in views}

            def segment(v):
                """Segmenter, depth support, GrabCut and the regressor on the mask's box of view v."""
                view = views[v]
                self.segment(imgs[v], view, root_uv[v], side)
                if cfg.mask_depth_support and v in keyed and view.mask is not None:
                    view.mask = view.mask & keyed[v]
                    if cfg.mask_refine == "grabcut":
                        with timer.phase("grabcut"):
                            view.mask = grabcut_refine(imgs[v], view.mask, keyed[v],
                                                       keying_colour(imgs[v], self.keying),
                                                       cfg.mask_refine_sure_erode_px, cfg.mask_refine_iterations)
                if cfg.refine_box_from_mask and view.mask is not None and view.mask.any():
                    b2 = box_of_mask(view.mask)
                    if b2 is not None and max(b2[2] - b2[0], b2[3] - b2[1]) >= cfg.min_box_px:
                        new = self.estimate(imgs[v], b2, side, cams[v])
                        new.mask, new.mask_score = view.mask, view.mask_score
                        view = new
                return view

            for v, view in zip(list(views), pool_map(segment, list(views))):
                views[v] = view
                if not view.mask_score >= cfg.min_mask_score:
                    masks[t, v] = view.mask.astype(np.uint8)
                    mask_score[t, v] = view.mask_score
                    boxes[t, v] = view.box
                    del views[v]
            mask_views[t, list(views)] = True
            if cfg.refine_box_from_mask and views:
                tri = self._triangulate_root(views, cams, P)
            for v, r in views.items():
                boxes[t, v] = r.box
                mask_score[t, v] = r.mask_score
                masks[t, v] = r.mask.astype(np.uint8)
                view_kp[t, v] = r.keypoints_2d
                if r.estimate is not None:
                    Rc = cams[v].R
                    go_w = (Rotation.from_matrix(Rc.T) * Rotation.from_rotvec(r.estimate.global_orient)).as_rotvec()
                    view_pose[t, v] = np.concatenate([go_w, r.estimate.hand_pose])
                    view_betas[t, v] = r.estimate.betas
            root_res[t] = tri.residual_px
            if tri.ok:
                root[t] = tri.point
                views_used[t] = tri.used
            # All 21 keypoints over the used views.
            use = [v for v in views if views_used[t, v]]
            if len(use) >= 2:
                und = {v: undistort_pixels(views[v].keypoints_2d, cams[v].color) for v in use}
                res_k = np.full((len(use), 21), np.nan)
                for k in range(21):
                    tk = triangulate_robust(P[use], np.stack([und[v][k] for v in use]),
                                            sigma_px=cfg.triangulation_sigma_px,
                                            max_residual_px=cfg.keypoint_max_residual_px)
                    res_k[:, k] = tk.residual_px
                    if tk.ok:
                        kp3[t, k] = tk.point
                        kp3_views[t, k] = tk.n_used
                for i, v in enumerate(use):
                    scale = 0.03 * views[v].window.side / cfg.crop_scale
                    r_i = res_k[i][np.isfinite(res_k[i])]
                    med = float(np.median(r_i)) if len(r_i) else np.inf
                    agree = 1.0 / (1.0 + (med / max(scale, 1.0)) ** 2)
                    view_conf[t, v] = float(views[v].mask_score) * agree
            elif len(use) == 1:
                view_conf[t, use[0]] = float(views[use[0]].mask_score)
            if cfg.depth_refine:
                dv = [v for v in (views if cfg.depth_all_views else use) if v in depths]
                depth_views[t, dv] = True
                with timer.phase("clouds"):
                    pv = {v: hand_points_world(depths[v], cams[v], views[v].mask, cfg.depth_erode_px,
                                               cfg.keying_min_height_m) for v in dv}
                    clouds[t] = hand_cloud(pv, {v: cams[v].center for v in pv}, cfg.depth_points_per_view,
                                           rng_seed=t)
            if use and self.regressor is not None:
                chosen[t] = use[int(np.argmax(view_conf[t, use]))]
            progress.advance("init frames", t + 1, T)
        t_views = time.perf_counter() - t_start

        # Shape: one participant and hand per sequence -> the median over used views.
        ok_views = views_used & np.all(np.isfinite(view_betas), -1)
        betas = np.median(view_betas[ok_views], axis=0).astype(np.float64) if ok_views.any() else np.zeros(10)
        if not np.all(np.isfinite(betas)):
            betas = np.zeros(10)
        j0 = model.rest_joints(betas)[0]
        full_pose = np.zeros((T, 48))
        if self.regressor is not None:
            for t in range(T):
                if chosen[t] >= 0:
                    full_pose[t] = view_pose[t, chosen[t]]
        else:
            full_pose = self._orient_from_keypoints(model, betas, kp3)
        transl = np.where(np.isfinite(root), root - j0, np.nan)
        n_used = views_used.sum(1)
        fit_ok = (n_used >= 2) & np.isfinite(root).all(1)
        if (cfg.keypoint_refine or self.regressor is None) and fit_ok.any():
            w = np.where(kp3_views >= 2, 1.0, 0.0) * fit_ok[:, None]
            with timer.phase("keypoint_fit"):
                fit = fit_mano_to_keypoints(layer, kp3, w, full_pose, np.nan_to_num(transl), betas,
                                            iterations=cfg.fit_iterations)
            full_pose = np.where(fit_ok[:, None], fit.full_pose, full_pose)
            transl = np.where(fit_ok[:, None], fit.transl, transl)
        depth_fitted = np.zeros(T, bool)
        if cfg.depth_refine:
            full_pose, transl, root, depth_fitted = self._depth_refine(
                layer, betas, full_pose, transl, root, clouds, view_pose, views_used, depth_views, masks, cams,
                pool_map)
        pose_pca = articulation_to_pca(full_pose[:, 3:], model.hands_components, cfg.pca_components)
        flags = np.where(skipped, FLAG_SKIPPED, np.where(n_used < 2, FLAG_FEW_VIEWS, 0)).astype(np.uint8)
        with torch.no_grad():
            kp_init = layer(torch.as_tensor(np.tile(betas, (T, 1)), dtype=torch.float64),
                            torch.as_tensor(full_pose, dtype=torch.float64),
                            transl=torch.as_tensor(np.nan_to_num(transl))).keypoints.numpy()
        kp_init[~np.isfinite(transl).all(1)] = np.nan

        def put(name, data, **attrs):
            ds = f.create_dataset(name, data=data)
            for k, v in attrs.items():
                ds.attrs[k] = v

        put("boxes", boxes)
        put("mask_score", mask_score)
        put("view_pose", view_pose)
        put("view_betas", view_betas)
        put("view_keypoints_2d", view_kp)
        put("view_confidence", view_conf)
        put("view_root_residual_px", root_res)
        put("views_used", views_used)
        put("depth_views", depth_views)
        put("mask_views", mask_views)
        put("has_detection", has_detection)
        put("chosen_view", chosen)
        put("root", root)
        put("keypoints", kp3)
        put("full_pose", full_pose.astype(np.float32))
        put("pose_pca", pose_pca.astype(np.float32))
        put("betas", np.tile(betas, (T, 1)).astype(np.float32))
        put("transl", transl)
        put("init_keypoints", kp_init.astype(np.float32))
        put("flags", flags)
        f.attrs["hand_side"] = side
        f.attrs["backend"] = cfg.backend
        f.attrs["view_tokens"] = list(STATIC_TOKENS)
        n_init = int((~skipped).sum())
        out.metrics.update({
            "frames": float(T), "frames_initialized": float(n_init),
            "flagged_frames": float((flags & FLAG_FEW_VIEWS > 0).sum()),
            "views_used_median": float(np.median(n_used[~skipped])) if n_init else 0.0,
            "detections": float(has_detection.sum()),
            "s_per_frame": (time.perf_counter() - t_start) / max(n_init, 1),
            "views_s_per_frame": t_views / max(n_init, 1), "depth_fitted_frames": float(depth_fitted.sum()),
            "seconds": time.perf_counter() - t_start, **timer.metrics(),
        })
        out.summary["models"] = {k: file_digest(p) for k, p in resolved_models(cfg).items()}

    def _depth_refine(self, layer, betas, full_pose, transl, root, clouds, view_pose, views_used, depth_views,
                      masks, cams, pool_map=map):
        """Rigid (optionally articulated) fit of the init hand to each frame's depth cloud
        (`egopressure.init.depth_fit`) and the masks of its `depth_views` (T, V) bool; the regressor
        poses of `views_used` (T, V) are the orientation candidates. Returns full_pose, transl, root
        (the fitted wrist) and the frames fitted (T,) bool. Frames without enough depth points keep
        their input. `pool_map`: the map the frames' rigid fits and the articulated fit's starts run
        through (`run`)."""
        import torch

        from egopressure.init.depth_fit import ViewEvidence, fit_mano_to_clouds, fit_rigid_to_points, \
            sample_surface, surface_samples

        cfg = self.cfg
        T = len(full_pose)
        full_pose, transl, root = full_pose.copy(), transl.copy(), root.copy()
        fitted = np.zeros(T, bool)
        starts: list[list] = [[] for _ in range(T)]
        sid, sw = surface_samples(layer.model.faces)
        b1 = torch.as_tensor(np.asarray(betas, np.float64)[None])
        timer = self.timer
        t_rigid = time.perf_counter()

        def rigid_fits(t):
            """Frame t's rigid fits from every candidate orientation, best first ([]: none)."""
            c = clouds[t]
            if c is None or len(c) < cfg.depth_min_points or not np.all(np.isfinite(transl[t])):
                return []
            cands = [full_pose[t]]
            if cfg.depth_orientation_candidates:
                cands += [view_pose[t, v].astype(np.float64) for v in np.nonzero(views_used[t])[0]
                          if np.all(np.isfinite(view_pose[t, v]))]
            with torch.no_grad():
                outs = layer(b1.expand(len(cands), 10), torch.as_tensor(np.stack(cands)),
                             transl=torch.as_tensor(np.tile(transl[t], (len(cands), 1))))
            fits = []
            for i, p in enumerate(cands):
                vs = sample_surface(outs.vertices[i].numpy(), sid, sw)
                ns = sample_surface(outs.normals[i].numpy(), sid, sw)
                fit = fit_rigid_to_points(vs, ns, outs.keypoints[i, 0].numpy(), c, iterations=cfg.depth_iterations,
                                          scale_start_m=5 * cfg.depth_scale_m, scale_end_m=cfg.depth_scale_m)
                if np.isfinite(fit.cost):
                    go = (Rotation.from_matrix(fit.R) * Rotation.from_rotvec(p[:3])).as_rotvec()
                    # MANO's global orientation turns the hand about its root joint, the pivot of the
                    # fit: the rotated hand is the pose with the composed orientation, plus fit.t.
                    fits.append((fit.cost, np.concatenate([go, p[3:]]), transl[t] + fit.t))
            fits.sort(key=lambda f: f[0])
            return fits

        for t, fits in enumerate(pool_map(rigid_fits, range(T))):
            if fits:
                starts[t] = fits
                full_pose[t], transl[t] = fits[0][1], fits[0][2]
                fitted[t] = True
        timer.add("depth_rigid", time.perf_counter() - t_rigid)
        if cfg.depth_articulated and fitted.any():
            t_art = time.perf_counter()
            evidence = [[ViewEvidence.from_mask(masks[t, v] > 0, cams[v].R, cams[v].T, cams[v].color)
                         for v in np.nonzero(depth_views[t])[0]] if fitted[t] else [] for t in range(T)]
            best_cost = np.full(T, np.inf)
            fp_best, tr_best = full_pose.copy(), transl.copy()
            n_starts = cfg.depth_articulated_starts + int(cfg.depth_neutral_start)

            def articulated_fit(k):
                """Start k: each frame's k-th best rigid fit (frames with fewer candidates sit out);
                the last, with `depth_neutral_start`: the best rigid fit, articulation neutral.
                None where no frame takes part. (The starts are independent: they run in the pool.)"""
                neutral = cfg.depth_neutral_start and k == n_starts - 1
                rank = 0 if neutral else k  # which rigid fit the start takes
                use = np.array([fitted[t] and len(starts[t]) > rank for t in range(T)])
                if not use.any():
                    return None
                fp0, tr0 = full_pose.copy(), transl.copy()
                for t in np.nonzero(use)[0]:
                    fp0[t], tr0[t] = starts[t][rank][1], starts[t][rank][2]
                    if neutral:
                        fp0[t, 3:] = layer.model.hands_mean
                return fit_mano_to_clouds(layer, [clouds[t] if use[t] else None for t in range(T)], evidence,
                                          fp0, tr0, betas, layer.model.hands_components,
                                          n_pca=cfg.pca_components, outer=cfg.depth_articulated_rounds,
                                          iterations=cfg.depth_articulated_iterations, scale_m=cfg.depth_scale_m,
                                          scale_start_m=3 * cfg.depth_scale_m, pca_prior=cfg.depth_pca_prior,
                                          silhouette_weight=cfg.depth_silhouette_weight,
                                          pad_band_m=cfg.keying_min_height_m + 0.002 if cfg.mask_depth_support
                                          else 0.0, pad_weight=cfg.depth_pad_weight,
                                          intersection_weight=cfg.depth_intersection_weight,
                                          intersection_rounds=cfg.depth_intersection_rounds, timer=timer)

            for cf in pool_map(articulated_fit, range(n_starts)):  # in start order: ties keep the earlier
                if cf is None:
                    continue
                better = cf.fitted & (cf.cost < best_cost)
                fp_best[better], tr_best[better], best_cost[better] = cf.full_pose[better], cf.transl[better], \
                    cf.cost[better]
            full_pose, transl = fp_best, tr_best
            timer.add("depth_articulated", time.perf_counter() - t_art)
        if fitted.any():
            with torch.no_grad():
                kp = layer(b1.expand(T, 10), torch.as_tensor(full_pose),
                           transl=torch.as_tensor(np.nan_to_num(transl))).keypoints.numpy()
            root = np.where(fitted[:, None], kp[:, 0], root)
        return full_pose, transl, root, fitted

    def _triangulate_root(self, views: dict, cams, P):
        from egopressure.init.triangulation import triangulate_robust

        V = len(cams)
        uv = np.full((V, 2), np.nan)
        for v, r in views.items():
            uv[v] = undistort_pixels(r.keypoints_2d[:1], cams[v].color)[0]
        return triangulate_robust(P, uv, np.isfinite(uv).all(1), sigma_px=self.cfg.triangulation_sigma_px,
                                  max_residual_px=self.cfg.max_residual_px)

    @staticmethod
    def _orient_from_keypoints(model, betas, kp3: np.ndarray) -> np.ndarray:
        """Initial full pose (T, 48) for a keypoint-only backend: the flat hand
        rotated onto the triangulated palm (wrist and the four MCPs, Kabsch)."""
        import torch

        from egopressure.hand.lbs import HandLayer

        rest = HandLayer(model)(torch.as_tensor(np.asarray(betas, np.float64)[None]),
                                torch.zeros(1, 48, dtype=torch.float64)).keypoints[0].numpy()
        palm = [0, 5, 9, 13, 17]
        out = np.zeros((len(kp3), 48))
        for t, k in enumerate(kp3):
            q = k[palm]
            if not np.all(np.isfinite(q)):
                continue
            a, b = rest[palm] - rest[0], q - q[0]
            U, _, Vt = np.linalg.svd(b.T @ a)
            D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
            out[t, :3] = Rotation.from_matrix(U @ D @ Vt).as_rotvec()
        return out


__all__ = ["FLAG_FEW_VIEWS", "FLAG_SKIPPED", "Initializer", "ViewResult"]
