"""Dotted-path access to any tree of frozen config dataclasses: the `--set KEY=VALUE` engine.

`apply_overrides` sets every dotted key at once and rebuilds the tree, so each dataclass
validates its own fields and an error names the dotted path the user typed; `to_dict`,
`from_dict` and `flatten` round-trip a tree through plain dicts. It knows no schema: the
scenario's is microsim/config.py, the training run's imitation/config.py.
"""
from dataclasses import fields, is_dataclass

from microsim.errors import ConfigError


def to_dict(cfg):
    """Nested plain dict of every resolved value."""
    out = {}
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = to_dict(v) if is_dataclass(v) else v
    return out


def from_dict(d, base=None):
    """Rebuild a config from `to_dict` output (unknown keys are errors); a ScenarioConfig unless `base` says."""
    if base is None:
        from microsim.config import ScenarioConfig
        base = ScenarioConfig()
    return apply_overrides(base, flatten(d))


def flatten(d, prefix=""):
    """A nested dict as {dotted key: value}, in the dict's order: the inverse of grouping keys by their dots."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def known_keys(cfg=None, prefix=""):
    """Every dotted key of a config tree (a ScenarioConfig unless given)."""
    if cfg is None:
        from microsim.config import ScenarioConfig
        cfg = ScenarioConfig()
    keys = []
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        if is_dataclass(v):
            keys += known_keys(v, prefix + f.name + ".")
        else:
            keys.append(prefix + f.name)
    return keys


def _parse(key, raw, typ):
    if not isinstance(raw, str):
        if isinstance(raw, bool):
            if typ is bool:
                return raw
        elif typ is bool and isinstance(raw, int) and raw in (0, 1):
            return bool(raw)
        elif typ is float and isinstance(raw, (int, float)):
            return float(raw)
        elif typ is int and isinstance(raw, int):
            return raw
        elif typ is str and isinstance(raw, str):
            return raw
        raise ConfigError(f"{key}={raw!r} is not a valid {typ.__name__}")
    try:
        if typ is bool:
            low = raw.strip().lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if typ is int:
            return int(raw)
        if typ is float:
            return float(raw)
        return str(raw)
    except ValueError:
        raise ConfigError(f"{key}={raw!r} is not a valid {typ.__name__}") from None


def apply_overrides(cfg, overrides):
    """Return cfg with every dotted KEY=VALUE applied at once, then validated.

    All keys are set before any config is rebuilt, so the order of the overrides never matters
    (`ring.vehicles=100` with `ring.length=1000` works either way). Unknown keys and bad values
    raise ConfigError."""
    tree = _tree(cfg)
    for key, raw in overrides.items():
        node, typ = tree, type(cfg)
        parts = key.split(".")
        for depth, part in enumerate(parts):
            names = {f.name: f for f in fields(typ)}
            if part not in names:
                where = ".".join(parts[:depth])
                raise ConfigError(f"unknown key {key!r}; known keys{' under ' + where if where else ''}: "
                                  f"{', '.join(sorted(names))}")
            ftype = names[part].type
            last = depth == len(parts) - 1
            if is_dataclass(ftype):
                if last:
                    raise ConfigError(f"{key!r} is a group; set one of its fields, e.g. {key}.{fields(ftype)[0].name}")
                node, typ = node[part], ftype
            elif not last:
                raise ConfigError(f"unknown key {key!r}; {'.'.join(parts[:depth + 1])} has no sub-keys")
            else:
                node[part] = _parse(key, raw, ftype)
    return _build(type(cfg), tree)


def _tree(obj):
    return {f.name: (_tree(getattr(obj, f.name)) if is_dataclass(getattr(obj, f.name)) else getattr(obj, f.name))
            for f in fields(obj)}


def _build(cls, tree):
    kw = {}
    for f in fields(cls):
        if is_dataclass(f.type):
            try:
                kw[f.name] = _build(f.type, tree[f.name])
            except ConfigError as e:
                raise e.within(f.name) from None
        else:
            kw[f.name] = tree[f.name]
    return cls(**kw)


def parse_set_args(items):
    """['idm.a=1.0', ...] -> {'idm.a': '1.0', ...}."""
    out = {}
    for item in items or ():
        if "=" not in item:
            raise ConfigError(f"--set {item!r} must have the form KEY=VALUE, e.g. idm.a=1.0")
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out
