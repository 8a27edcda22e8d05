"""The report of the speed run and of `--memory-options`: the Markdown tables and the lines around them."""

import statistics

from common import IMAGE_SIZE, PAPER_DEFAULT, TRAIN_BATCH


def _ratio(a, b):
    return f"{a / b:.2f}×" if a and b else "—"


def _train_cells(tr) -> tuple[str, str]:
    if tr["status"] == "ok":
        return f"{tr['step_median_s']:.1f}", f"{tr['peak_gb']:.1f}"
    return tr["status"], (
        f"> {tr['mem_cap_gb']:.1f}" if tr["status"] == "OOM" and "mem_cap_gb" in tr else "—"
    )


def table(rows, train, gemm, labels) -> str:
    head = [
        "policy",
        "prec.",
        "params M (trainable)",
        "GFLOP/chunk",
        "counted",
        "chunk s (min–max)",
        "per action ms",
        "chunk ×SmolVLA",
        "per action ×SmolVLA",
        "GFLOP/s",
        "% GEMM peak",
        "train step s (b=8)",
        "train ×SmolVLA",
        "peak mem GB",
        "mem ×SmolVLA",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for precision in [p for p in ("fp32", "bf16") if p in gemm]:
        ref = rows.get("SmolVLA", {}).get(precision)
        ref_train = train.get(("SmolVLA", precision, ()), {})
        for label in [lb for lb in labels if precision in rows[lb]]:  # onnx rows: fp32 only
            row, m = rows[label], rows[label][precision]
            counted = row["flop_counted"] / 1e9 if "flop_counted" in row else None
            gflop = row["flop_model"]["total"] / 1e9 if "flop_model" in row else counted
            per_action = m["median_s"] / row["n_action_steps"]
            ref_action = ref["median_s"] / rows["SmolVLA"]["n_action_steps"] if ref else None
            achieved = gflop / m["median_s"]
            tr = train.get((label, precision, ()))
            tr_s, tr_mem = _train_cells(tr) if tr else ("—", "—")
            both_ok = tr is not None and tr["status"] == "ok" and ref_train.get("status") == "ok"
            tr_ratio = _ratio(tr["step_median_s"], ref_train["step_median_s"]) if both_ok else "—"
            mem_ratio = _ratio(tr["peak_gb"], ref_train["peak_gb"]) if both_ok else "—"
            lines.append(
                "| "
                + " | ".join(
                    [
                        label,
                        precision,
                        f"{row['params_total'] / 1e6:.0f} ({row['params_trainable'] / 1e6:.0f})",
                        f"{gflop:.0f}" + ("" if "flop_model" in row else "*"),
                        "—" if counted is None else f"{counted:.0f}",
                        f"{m['median_s']:.2f} ({m['min_s']:.2f}–{m['max_s']:.2f})",
                        f"{per_action * 1e3:.0f}",
                        _ratio(m["median_s"], ref and ref["median_s"]),
                        _ratio(per_action, ref_action),
                        f"{achieved:.0f}",
                        f"{100 * gemm_share(label, row, m['median_s'], gemm, precision):.0f} %",
                        tr_s,
                        tr_ratio,
                        tr_mem,
                        mem_ratio,
                    ]
                )
                + " |"
            )
    return "\n".join(lines)


def gemm_share(label, row, seconds, gemm, precision) -> float:
    """The chunk's matmul FLOPs over its time, as a share of the GEMM rate of the precision each part runs
    in: the time its FLOPs take at those rates / the time measured. An int8 onnx row runs the head's Euler
    steps at the int8 rate and the encoder at the fp32 rate; every other row runs all at `precision`'s."""
    if "int8" in label and "flop_model" in row:
        steps = row["flop_model"]["head_all_steps"]
        ideal = (row["flop_model"]["total"] - steps) / gemm["fp32"]["best"] + steps / gemm["int8"]["best"]
        return ideal / 1e9 / seconds
    gflop = row["flop_model"]["total"] / 1e9 if "flop_model" in row else row["flop_counted"] / 1e9
    return gflop / seconds / gemm[precision]["best"]


def memory_table(train) -> str:
    """One row per (precision, options) of the paper-default model. Ratios are against the first row of
    the same precision that fit in memory (marked "ref"), so an option's effect shows even when "none"
    runs out."""
    head = (
        "| model | prec. | options | train step s (b=8) | of it: clip + AdamW s | peak mem GB | step ×ref "
        "| mem ×ref |"
    )
    lines, refs = [head, "|" + "---|" * 8], {}
    for (label, precision, options), tr in train.items():
        if tr["status"] == "ok":
            refs.setdefault(precision, tr)
        ref = refs.get(precision)
        step, mem = _train_cells(tr)
        ratios = (
            (_ratio(tr["step_median_s"], ref["step_median_s"]), _ratio(tr["peak_gb"], ref["peak_gb"]))
            if tr["status"] == "ok"
            else ("—", "—")
        )
        name = " + ".join(options) or "none"
        opt = f"{tr['optimizer_median_s']:.2f}" if tr["status"] == "ok" else "—"
        lines.append(
            f"| {label} | {precision} | {name}{' (ref)' if tr is ref else ''} | {step} | {opt} | {mem} | "
            f"{ratios[0]} | {ratios[1]} |"
        )
    return "\n".join(lines)


def _peak(device) -> str:
    cpu = "peak RSS of the training subprocess (model build included)"
    return cpu if device == "cpu" else "torch.cuda.max_memory_allocated"


def memory_report(train, info, device, steps, warmup) -> str:
    return (
        f"\nTraining memory options, {PAPER_DEFAULT} (paper defaults), batch {TRAIN_BATCH}, device "
        f"{device}, {machine_label(info)}, torch {info['torch']}; median of {steps} step(s)"
        f"{' after 1 warm-up' if warmup else ''}, one subprocess per row; peak mem = {_peak(device)}\n"
        + memory_table(train)
        + (f"\nnot run: {info['skipped']}" if "skipped" in info else "")
    )


def speed_report(rows, train, gemm, labels, info, device, repeats, steps, warmup, not_trained) -> str:
    """`gemm`: the GEMM rates measured at the start and at the end ("gemm_start", "gemm_end")."""
    start, end = gemm["gemm_start"], gemm["gemm_end"]
    gemm = {
        p: {
            "best": max(start[p]["best"], end[p]["best"]),
            "median": statistics.median([start[p]["median"], end[p]["median"]]),
        }
        for p in start
    }
    lines = [
        f"\nSimVLA vs SmolVLA vs X-VLA — random weights, real sizes, 2 views × {IMAGE_SIZE} px, batch 1 "
        f"inference, device {device}",
        f"machine: {machine_label(info)}, {info['cores']} cores, torch {info['torch']} "
        f"({info['threads']} threads)"
        + (f", {info['gpu']}" if "gpu" in info else "")
        + f"; load avg start {info['load_avg_start'][0]:.1f}, end {info['load_avg_end'][0]:.1f}",
        "GEMM 2048³ ceiling (best of start/end): "
        + ", ".join(f"{p} {g['best']:.0f} GFLOP/s (median {g['median']:.0f})" for p, g in gemm.items()),
        f"chunk: median of {repeats} after 1 warm-up, one process per row; training (batch {TRAIN_BATCH}): "
        f"median of {steps} step(s){' after 1 warm-up' if warmup else ', first step, no warm-up'}, "
        "one subprocess per row\n",
        table(rows, train, gemm, labels),
        "\nGFLOP/chunk: SimVLA rows from the analytic model (simvla_flops, flops.py), * = the FLOP counter; "
        "'counted' = torch's FLOP counter with the math SDPA kernel (matmuls only).",
        "per action = chunk / n_action_steps ("
        + ", ".join(
            dict.fromkeys(
                f"{lb.split()[0]} {rows[lb]['n_action_steps']} of {rows[lb]['chunk_size']}" for lb in labels
            )
        )
        + "); ×SmolVLA compares rows of the same precision.",
        "bf16: "
        + (
            "; ".join(dict.fromkeys(f"{lb.split()[0]}: {rows[lb]['bf16_mode']}" for lb in labels))
            if "bf16" in gemm
            else f"not run: {info.get('skipped', '--precisions fp32')}"
        )
        + ". Training bf16 = torch.autocast (as lerobot-train with --policy.dtype=bfloat16); "
        "X-VLA also casts its weights.",
        f"peak mem: {_peak(device)}; OOM = the subprocess crossed the memory cap shown "
        "(90 % of free memory at its start, at most --mem-cap-gb) and stopped itself.",
    ]
    for label in (lb for lb in labels if "profile" in rows[lb]):
        for precision, ops in rows[label]["profile"].items():
            lines.append(
                f"\ntop ops of one chunk, {label} {precision} (torch.profiler, self CPU time):\n{ops}"
            )
    if not_trained:
        lines.append("training not run (—): " + "; ".join(f"{lb}: {why}" for lb, why in not_trained.items()))
    return "\n".join(lines)


def machine_label(info: dict) -> str:
    """The CPU's model and whether it computes bf16 natively: every CPU figure is labelled with both."""
    native, why = info["bf16_native"]
    return f"{info['cpu']} (bf16 {'native' if native else 'not native'}: {why})"
