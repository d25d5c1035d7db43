"""``stacklsh info``: a model's description (:meth:`StackedLSHClassifier.describe
<stacklsh.model.StackedLSHClassifier.describe>`) as text."""

from __future__ import annotations


def _gain(candidate: dict) -> str:
    """A code-shape candidate's held-out gain and its standard error, in bits."""
    stderr = f" +/- {candidate['stderr_bits']:.3f}" if "stderr_bits" in candidate else ""
    return f"{candidate['gain_bits']:.3f}{stderr} bits"


def _scale_line(scale: dict) -> str:
    """The scale of the model's lengths and how it was set."""
    if isinstance(scale["factor"], str):
        return "scale: auto, from the training clouds' point spacing at fit time"
    line = f"scale: {scale['factor']:g} (every length of the features and the context times this"
    if "point_spacing_m" in scale:
        return f"{line}; from the training clouds' point spacing, {scale['point_spacing_m']:.3f} m, against Oakland's {scale['reference_spacing_m']:.3f} m)"
    return f"{line}; given)"


def format_description(doc: dict) -> str:
    """The description as a few lines and a class table, for a terminal."""
    m, f = doc["method"], doc["features"]
    lines = [
        f"method: {'stacked ' if m['stacked'] else ''}LSH {m['local']}, b={m['bits']}, h={m['hamming_radius']}, {m['folds']} folds",
        f"features: {f['set']} (revision {f['revision']}" + (f", {f['per_point']} per point)" if "per_point" in f else ")"),
        _scale_line(doc["scale"]),
        "per-point attributes: " + (", ".join(doc["attributes"]) + " (a cloud to label must carry them)" if doc.get("attributes") else "none (geometry alone)"),
    ]
    if doc.get("attribute_means_m"):
        lines.append("their means around each point, over cubes of half-width " + ", ".join(f"{s:g}" for s in doc["attribute_means_m"]) + " m")
    if "reach_m" in doc:
        lines.append(f"reach: {doc['reach_m']:.1f} m (a label depends on the points this near; the halo of a tile), lattice unit {doc['lattice_unit_m']:g} m")
    if "code_choice" in doc:
        choice = doc["code_choice"]
        asked = f"bits={choice['bits']!r}, hamming_radius={choice['hamming_radius']!r}"
        by = choice["by"] + (f", {choice['rule']} rule" if "rule" in choice else "")
        if "chosen" in choice:
            chosen, best = choice["chosen"], choice.get("best", choice["chosen"])
            of = f"of {len(choice['candidates'])} candidates"
            if (best["bits"], best["hamming_radius"]) == (chosen["bits"], chosen["hamming_radius"]):
                why = f"the best {of}"
            else:  # the simplest within one standard error of the best
                why = f"the best {of}: b={best['bits']}, h={best['hamming_radius']}, {_gain(best)}"
            lines.append(f"code shape: {asked}, chosen by {by}: b={chosen['bits']}, h={chosen['hamming_radius']} (gain {_gain(chosen)}; {why})")
        else:
            lines.append(f"code shape: {asked}, chosen by {by} at fit time")
    if "online" in doc:
        replay = doc["online"]["replay"]
        lines.append(f"online: replays {replay:g} of each labelled batch from an even sample of its past" if replay else "online: no replay (learns the new rows alone)")
    if "learned" in doc:
        learned = doc["learned"]
        lines.append(f"learned: {learned['points']:,} labelled points, {learned['codes_populated']} of {learned['codes']} codes populated"
                     + ("" if learned["final_classifier"] else ", no final classifier yet"))
    lines.append(f"classes ({len(doc['classes'])}):")
    for c in doc["classes"]:
        codes = f"  reads {', '.join(map(str, c['reads']))}  writes {c['writes']}" if "reads" in c else ""
        if c.get("retired"):
            codes = "  (removed: never predicted)"
        lines.append(f"  {c['index']:>3}  {c['name']:<24}{codes}")
    if doc["ignore"]:
        lines.append(f"ignored codes (not labelled): {', '.join(map(str, doc['ignore']))}")
    return "\n".join(lines)
