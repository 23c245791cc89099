"""The kitting report: success rates with 95 % Wilson intervals, kitting.md, Fig. 2, kitting_failures.png."""
import math

import numpy as np

from kitting_scenes import HEIGHT_TOL, STRICT_TOL, TILT_TOL, YAW_TOL
from stats import mcnemar_exact, wilson
from util import pyplot, save_figure

TOP_FRACTION = 0.10              # Fig. 2: the top 10% of Eq. 1 scores are shown in red
# The first test a single step fails ('stopped': the policy said the kit was done before its step); every
# goal face can be reached by a top grasp, so a wrong face is a side grasp or a box that tipped over.
FAILURES = ('stopped', 'wrong object', 'right object, wrong place', 'wrong face: side face grasped',
            'wrong face: top face grasped', 'wrong yaw', 'not at its height', 'success')
COLOURS = ('#4d4d4d', '#b2182b', '#ef8a62', '#fddbc7', '#c2a5cf', '#67a9cf', '#f6e8c3', '#1a9850')


def failure_mode(step):
    """The first test a kitting.StepRecord fails, in FAILURES order, or 'success'."""
    if not step.pick_ok:
        return 'wrong object'
    if not step.place_ok:
        return 'right object, wrong place'
    if not step.face_ok:
        return 'wrong face: top face grasped' if step.top_grasp else 'wrong face: side face grasped'
    if not step.pose_ok:
        return 'wrong yaw'
    return 'success' if step.kitted else 'not at its height'


def summarise(single, multi, tol):
    """Per-condition metrics of kitting.EpisodeRecords with 95% Wilson intervals (docs/kitting.md)."""
    steps = [r.steps[0] for r in single if r.steps]
    n = len(single)
    picks = sum(s.pick_ok for s in steps)
    places = sum(s.place_ok for s in steps)
    poses = sum(s.pose_ok for s in steps)
    kitted = sum(s.kitted for s in steps)
    landed = [s for s in steps if s.pick_ok and s.place_err_m is not None]      # right object, in the bin
    errs = [s.place_err_m for s in landed]
    yaw_errs = [s.yaw_err_deg for s in landed if s.yaw_err_deg is not None]
    # Note: objects of one episode are not independent: the per-object interval is a little optimistic.
    obj_n = sum(r.objects for r in multi)
    ci = lambda k, m: dict(zip(('p', 'lo', 'hi'), wilson(k, m)), k=int(k), n=int(m))
    modes = [failure_mode(r.steps[0]) if r.steps else 'stopped' for r in single]
    return dict(
        pick=ci(picks, n), place=ci(places, n), pose=ci(poses, n), kitted=ci(kitted, n),
        place_given_pick=ci(places, picks),
        side_grasp=ci(sum(not s.top_grasp for s in steps if s.pick_ok), picks),
        wrong_face=ci(sum(not s.face_ok for s in landed), len(landed)),
        pose_given_face=ci(sum(s.pose_ok for s in landed if s.face_ok),
                           sum(s.face_ok and s.place_ok for s in landed)),
        place_err_median_cm=float(np.median(errs) * 100) if errs else None,
        yaw_err_median_deg=float(np.median(yaw_errs)) if yaw_errs else None,
        failures={f: modes.count(f) for f in FAILURES},
        multi_object=ci(sum(r.objects_ok for r in multi), obj_n),
        multi_object_pose=ci(sum(r.objects_pose_ok for r in multi), obj_n),
        multi_kit=ci(sum(r.objects_ok == r.objects for r in multi), len(multi)),
        multi_kit_pose=ci(sum(r.objects_pose_ok == r.objects for r in multi), len(multi)),
        multi_object_kitted=ci(sum(r.objects_kitted for r in multi), obj_n),
        multi_kit_done=ci(sum(r.kit_done for r in multi), len(multi)),
        multi_kit_done_strict=ci(sum(r.kit_done_strict for r in multi), len(multi)),
        multi_strays_mean=float(np.mean([r.strays for r in multi])) if multi else None,
        multi_steps_mean=float(np.mean([len(r.steps) for r in multi])) if multi else None,
        multi_stopped=ci(sum(r.stopped for r in multi), len(multi)),
        multi_distractor_picks=int(sum(s.picked >= 0 and s.picked_goal < 0 and not s.undo
                                       for r in multi for s in r.steps)),
        multi_empty_picks=int(sum(s.picked < 0 and not s.undo for r in multi for s in r.steps)),
        multi_undos=int(sum(s.undo for r in multi for s in r.steps)),
        multi_left=left_budget(multi, tol),
        by_n_pre={int(k): dict(pick=ci(sum(r.steps[0].pick_ok for r in rs), len(rs)),
                               kitted=ci(sum(r.steps[0].kitted for r in rs), len(rs)))
                  for k in sorted({r.n_pre for r in single})
                  for rs in [[r for r in single if r.n_pre == k and r.steps]]},
        tol_m=tol, yaw_tol_deg=math.degrees(YAW_TOL), tilt_tol_deg=math.degrees(TILT_TOL),
        height_tol_m=HEIGHT_TOL, strict_tol_m=STRICT_TOL)


LEFT = ('kitted', 'in the kit at its pose, not at its height', 'in the kit, wrong face or yaw',
        'in the kit, wrong place', 'not in the kit')


def left_budget(multi, tol):
    """Where the goal boxes of the multi-step episodes end: {LEFT: count}."""
    out = dict.fromkeys(LEFT, 0)
    for r in multi:
        for err, pose, kit in zip(r.final_err_m, r.final_pose_ok, r.final_kitted):
            out[LEFT[0] if kit else LEFT[1] if pose else LEFT[4] if err is None else
                LEFT[3] if err > tol else LEFT[2]] += 1
    return out


def episode_hits(records, multi):
    """Per episode, in episode order: the single step's goal box kitted, or the multi-step kit done."""
    recs = sorted(records, key=lambda r: r.episode)
    return [bool(r.kit_done) for r in recs] if multi else [bool(r.steps and r.steps[0].kitted) for r in recs]


def paired_against(got, base):
    """Each condition of `got` against the condition base(name) (None: none) on the same scenes:
    the difference in single steps kitted and in kits done, percentage points, exact McNemar p-value."""
    out = {}
    for name, g in got.items():
        b = base(name)
        if b is None or b == name or b not in got:
            continue
        row = dict(base=b)
        for key, multi in (('kitted', False), ('kit_done', True)):
            x, y = episode_hits(g['multi' if multi else 'single'], multi), \
                episode_hits(got[b]['multi' if multi else 'single'], multi)
            row[key] = dict(diff_pp=100.0 * (sum(x) - sum(y)) / max(1, len(x)), p=mcnemar_exact(x, y),
                            better=int(sum(a and not c for a, c in zip(x, y))),
                            worse=int(sum(c and not a for a, c in zip(x, y))))
        out[name] = row
    return out


def markdown_table(summaries, n_goal_boxes, n_distractors, episodes, tol):
    """kitting.md's first table: one row per condition of {condition: summarise(...)}."""
    fmt = lambda c: ('-' if c['p'] is None
                     else f"{100 * c['p']:.0f} [{100 * c['lo']:.0f}, {100 * c['hi']:.0f}]")
    num = lambda v, f: '-' if v is None else f.format(v)
    lines = [f'Kitting, {n_goal_boxes} goal boxes, {n_distractors} distractors, {episodes} episodes per '
             f'protocol; % with 95% Wilson intervals. Place (position): the box centre within '
             f'{100 * tol:.0f} cm of its goal centre in the floor plane; place (pose): and the goal\'s face '
             f'up, tilted at most {math.degrees(TILT_TOL):.0f} deg, and the yaw within '
             f'{math.degrees(YAW_TOL):.0f} deg modulo the footprint\'s symmetry; kitted: and resting at its '
             f'goal height (within {100 * HEIGHT_TOL:.0f} cm). Kit done (multi-step, from an empty kit): '
             f'every goal box kitted and no other box in the kit; at {100 * STRICT_TOL:.0f} cm: the same '
             f'with the position within {100 * STRICT_TOL:.0f} cm (ravens\' tolerance). Strays: other boxes '
             f'left in the kit per scene; steps: multi-step steps taken per scene (at most '
             f'{n_goal_boxes + 2}); stopped: share of the multi-step scenes the policy ended itself (the '
             f'others ran to the step limit). Side grasp: share of the right objects grasped on a side face; '
             f'wrong face: share of the right objects placed on another face.',
             '',
             '| condition | pick | place (position) | place (pose) | kitted | side grasp | wrong face | '
             'median err (cm) | median yaw err (deg) | multi-step per object kitted | kit done | '
             f'kit done at {100 * STRICT_TOL:.0f} cm | strays | steps | stopped |',
             '|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|']
    for name, s in summaries.items():
        lines.append(f"| {name} | {fmt(s['pick'])} | {fmt(s['place'])} | {fmt(s['pose'])} | "
                     f"{fmt(s['kitted'])} | {fmt(s['side_grasp'])} | {fmt(s['wrong_face'])} | "
                     f"{num(s['place_err_median_cm'], '{:.1f}')} | "
                     f"{num(s['yaw_err_median_deg'], '{:.0f}')} | {fmt(s['multi_object_kitted'])} | "
                     f"{fmt(s['multi_kit_done'])} | {fmt(s['multi_kit_done_strict'])} | "
                     f"{num(s['multi_strays_mean'], '{:.2f}')} | {num(s['multi_steps_mean'], '{:.1f}')} | "
                     f"{fmt(s['multi_stopped'])} |")
    return '\n'.join(lines) + '\n'


def budget_table(summaries, paired, floors=None):
    """kitting.md's second table: the paired tests against the paper's row and each floor
    (floors = {floor: paired rows}), the multi-step failure budget, and the single step by n_pre."""
    floors = floors or {}
    n_pre = sorted({k for s in summaries.values() for k in s['by_n_pre']})
    fmt = lambda c: '-' if c['p'] is None else f"{100 * c['p']:.0f}"
    pp = lambda name, key, rows=paired: '-' if name not in rows else \
        f"{rows[name][key]['diff_pp']:+.0f} (p = {rows[name][key]['p']:.2g})"
    lines = ['', 'Paired against the paper\'s Eq. 1 / Eq. 2 row on the same scenes (learned_eq2 for learned '
             'conditions, colour_eq2 / untrained_eq2 for theirs; difference in percentage points, exact '
             'McNemar p-value), and a learned row against each floor with the same readings; the multi-step '
             'budget (goal boxes at the end, steps that picked a distractor or nothing, undos); single steps '
             'kitted by the number of goal boxes already kitted (n_pre).', '',
             '| condition | kitted vs Eq. 2 | kit done vs Eq. 2 | '
             + ''.join(f'kit done vs {f} | ' for f in floors)
             + ' | '.join(LEFT) + ' | distractor picks | empty picks | undos | '
             + ' | '.join(f'kitted, n_pre = {k}' for k in n_pre) + ' |',
             '|---' * (6 + len(floors) + len(LEFT) + len(n_pre)) + '|']
    for name, s in summaries.items():
        lines.append(f"| {name} | {pp(name, 'kitted')} | {pp(name, 'kit_done')} | "
                     + ''.join(f"{pp(name, 'kit_done', rows)} | " for rows in floors.values())
                     + ' | '.join(str(s['multi_left'][k]) for k in LEFT)
                     + f" | {s['multi_distractor_picks']} | {s['multi_empty_picks']} | {s['multi_undos']} | "
                     + ' | '.join(fmt(s['by_n_pre'][k]['kitted']) if k in s['by_n_pre'] else '-'
                                  for k in n_pre) + ' |')
    return '\n'.join(lines) + '\n'

def overlay_scores(rgb, S, stride, px):
    """Fig. 2 grasp panel: the top TOP_FRACTION of Eq. 1 cells tinted red, the argmax a green square."""
    img = rgb.astype(np.float32).copy()
    if S is not None:
        S = S.numpy()
        top = np.kron(S >= np.quantile(S, 1 - TOP_FRACTION), np.ones((stride, stride), bool))
        top = top[:img.shape[0], :img.shape[1]]
        grey = img.mean(-1, keepdims=True)
        img = np.where(top[..., None], 0.35 * grey + 0.65 * np.array([255, 0, 0]), 0.6 * grey + 0.4 * img)
    img = img.astype(np.uint8)
    r = max(stride // 2 + 1, 3)
    x0, x1 = max(px[0] - r, 0), min(px[0] + r, img.shape[1] - 1)
    y0, y1 = max(px[1] - r, 0), min(px[1] + r, img.shape[0] - 1)
    for t in range(max(1, img.shape[0] // 96)):
        img[y0 + t, x0:x1 + 1] = img[y1 - t, x0:x1 + 1] = (0, 255, 0)
        img[y0:y1 + 1, x0 + t] = img[y0:y1 + 1, x1 - t] = (0, 255, 0)
    return img


def turned_wrist(rgb, yaw):
    """Fig. 2 wrist panel turned by the tool's yaw (counter-clockwise on screen, as seen from above)."""
    from PIL import Image
    return np.asarray(Image.fromarray(rgb).rotate(math.degrees(yaw), resample=Image.BILINEAR,
                                                  fillcolor=(255, 255, 255)))    # the sky is white


def write_figure(path, rows, stride, title):
    """The paper's Fig. 2, one row per (kitting.EpisodeRecord, I_goal, kitting.StepViews): place bin
    before, goal, grasp bin with Eq. 1, wrist cam turned by the yaw, place bin after (place px, yaw arrow)."""
    plt = pyplot()
    heads = ('place bin before', 'goal', 'grasp bin: top 10% Eq. 1, argmax', 'wrist cam, turned by the yaw',
             'place bin after')
    fig, axes = plt.subplots(len(rows), 5, figsize=(13, 2.3 * len(rows) + 0.4), squeeze=False,
                             gridspec_kw=dict(width_ratios=[4, 4, 4, 3, 4]))
    for r, (rec, I_goal, v) in enumerate(rows):
        step = rec.steps[0]
        yaw = step.yaw or 0.0
        wrist = turned_wrist(v.wrist.rgb, yaw) if v.wrist is not None else np.full((8, 8, 3), 235, np.uint8)
        after = v.after if v.after is not None else v.kit
        panels = (v.kit.rgb, I_goal.rgb, overlay_scores(v.parts.rgb, v.S_grasp, stride, step.grasp_px), wrist,
                  after.rgb)
        for c, img in enumerate(panels):
            ax = axes[r, c]
            ax.imshow(img)
            ax.set_xticks([]), ax.set_yticks([])
            if r == 0:
                ax.set_title(heads[c], fontsize=8)
        if v.wrist is None:
            axes[r, 3].text(3.5, 3.5, 'nothing grasped', ha='center', va='center', fontsize=8)
        else:
            axes[r, 3].set_xlabel(f'yaw {math.degrees(yaw):+.0f} deg'
                                  + ('' if step.top_grasp else ', side face'), fontsize=7)
        if step.place_px is not None:
            x, y = step.place_px
            L = after.rgb.shape[1] / 10                       # arrow length, image px
            axes[r, 4].annotate('', xy=(x + L * math.cos(yaw), y - L * math.sin(yaw)), xytext=(x, y),
                                arrowprops=dict(arrowstyle='->', color='yellow', lw=1.5))
            axes[r, 4].plot(x, y, 'x', color='yellow', ms=7, mew=2)
        err = '-' if step.place_err_m is None else f'{100 * step.place_err_m:.1f} cm'
        yerr = '' if step.yaw_err_deg is None else f', {step.yaw_err_deg:.0f} deg'
        axes[r, 0].set_ylabel(f"ep {rec.episode}, {rec.n_pre} in kit\npick {'ok' if step.pick_ok else 'x'}, "
                              f"kitted {'ok' if step.kitted else 'x'}\n({err}{yerr}"
                              f"{'' if step.face_ok or step.place_err_m is None else ', face'})", fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    save_figure(fig, path)


def write_failures(path, summaries):
    """kitting_failures.png: per condition, the single steps by their first failed test, as shares."""
    plt = pyplot()
    names = list(summaries)
    fig, ax = plt.subplots(figsize=(8, 0.45 * len(names) + 1.6))
    left = np.zeros(len(names))
    for f, col in zip(FAILURES, COLOURS):
        share = np.array([summaries[n]['failures'][f] / max(1, sum(summaries[n]['failures'].values()))
                          for n in names])
        ax.barh(range(len(names)), 100 * share, left=100 * left, color=col, label=f)
        left += share
    ax.set_yticks(range(len(names)), names, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(0, 100)
    ax.set_xlabel('% of single-step episodes (every goal face is reachable by a top grasp)')
    ax.legend(fontsize=7, ncol=3, loc='lower center', bbox_to_anchor=(0.5, 1.0), frameon=False)
    fig.tight_layout()
    save_figure(fig, path)
