"""Which image goes with which mask: pairing by file name, by list file, or by a names list.

Every function returns ``(pairs, problems)``; a problem names the file (and the list file's line)
so that a source can raise them all at once and ``data check`` can print them. List files are
read forgivingly: CRLF or CR line endings, a byte-order mark and stray ``\\r`` inside a line (what
``awk`` makes of a CRLF file) are dropped, and a listed name may carry its image extension.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


@dataclass(frozen=True)
class Pair:
    image: Path
    mask: Path
    name: str


# ---------------------------------------------------------------------------------------------
# List files


def list_lines(path: Path) -> list[tuple[int, str]]:
    """``(line number, text)`` of the non-blank, non-comment lines of a list file; only ``\\n``
    ends a line, every ``\\r`` is dropped (CRLF files, and awk output made from them)."""
    text = path.read_bytes().decode("utf-8-sig", errors="replace")
    out = []
    for n, line in enumerate(text.split("\n"), start=1):
        line = line.replace("\r", "").strip()
        if line and not line.startswith("#"):
            out.append((n, line))
    return out


def strip_image_ext(name: str) -> str:
    """``'0.png'`` → ``'0'``, ``'0.png.png'`` → ``'0'``; other dots stay (``'a.b'``)."""
    while Path(name).suffix.lower() in IMAGE_EXTS:
        name = name[: -len(Path(name).suffix)]
    return name


def _resolve(root: Path, text: str) -> Path:
    path = Path(text)
    if path.is_absolute() and path.exists():
        return path
    return root / text.lstrip("/")


_INNER_EXT = re.compile("|".join(re.escape(e) for e in IMAGE_EXTS) + r"(?=.)", re.IGNORECASE)


def _existing(path: Path) -> Path | None:
    """``path``, or the one file beside it with the same name up to image extensions (a list
    naming ``0.png`` where the file is ``0.jpg``, ``0.png.png``, or ``0.png_l.png`` for
    ``0_l.png``: ids that carried their extension into a pattern)."""
    if path.is_file():
        return path
    if not path.parent.is_dir():
        return None
    hits = set()
    for stem in dict.fromkeys((strip_image_ext(path.name),
                               strip_image_ext(_INNER_EXT.sub("", path.name)))):
        if stem:
            hits |= {p for ext in IMAGE_EXTS for p in (path.parent / (stem + ext),
                                                         path.parent / (stem + ext.upper()))
                     if p.is_file()}
    return hits.pop() if len(hits) == 1 else None


Names = Callable[[str], tuple[Pair | None, str]]


def pairs_from_list(root: str | Path, list_file: str | Path, resolve=_resolve,
                    names: Names | None = None) -> tuple[list[Pair], list[str]]:
    """Pairs from a list file of ``image_path mask_path`` lines (relative to ``root``), or, with
    ``names``, of lines holding one name each (``names(name) -> (pair | None, why not)``).

    Returns ``(pairs, problems)``; every problem names the list file's line or the missing file.
    """
    root, list_file = Path(root), Path(list_file)
    if not list_file.is_absolute() and (root / list_file).is_file():
        list_file = root / list_file  # relative names are looked up under the root first
    if not list_file.is_file():
        return [], [f"list file not found: {list_file}"]
    pairs, problems = [], []
    for n, line in list_lines(list_file):
        fields = line.split()
        if len(fields) == 1 and names is not None:
            pair, why = names(fields[0])
            if pair is None:
                problems.append(f"{list_file}:{n}: {why}")
            else:
                pairs.append(pair)
            continue
        if len(fields) != 2:
            expected = "'image_path mask_path' or one name" if names else "'image_path mask_path'"
            problems.append(f"{list_file}:{n}: expected {expected}, got {line!r}")
            continue
        listed = [resolve(root, f) for f in fields]
        found = [_existing(p) for p in listed]
        if None in found:
            problems.extend(f"missing file {p} ({list_file}:{n})"
                            for p, f in zip(listed, found, strict=True) if f is None)
            continue
        pairs.append(Pair(found[0], found[1], found[0].stem))
    if not pairs and not problems:
        problems.append(f"list file {list_file} lists no pairs")
    return pairs, problems


# ---------------------------------------------------------------------------------------------
# Pairing by name

def _files_by_key(folder: Path, exts: Sequence[str]) -> tuple[dict[str, Path], list[str]]:
    files: dict[str, Path] = {}
    problems = []
    for path in sorted(folder.rglob("*")):
        if path.is_file() and path.suffix.lower() in exts:
            key = path.relative_to(folder).with_suffix("").as_posix()
            if key in files:
                problems.append(f"two files share the stem '{key}': {files[key]} and {path}")
            files[key] = path
    return files, problems


def pairs_from_stems(image_dir: str | Path, mask_dir: str | Path,
                     mask_suffix: str = "") -> tuple[list[Pair], list[str]]:
    """Pairs images and masks whose paths below the two folders match up to the extension, the
    mask's name ending in ``mask_suffix`` (``N.jpg`` ↔ ``N_l.png`` with ``'_l'``).

    The two folders may be one (``data.image_dir == data.mask_dir``) when ``mask_suffix`` tells
    masks from images. Unpaired files that a different suffix would pair become one hint line.
    """
    image_dir, mask_dir = Path(image_dir), Path(mask_dir)
    problems = [f"directory not found: {d}" for d in dict.fromkeys((image_dir, mask_dir))
                if not d.is_dir()]
    if problems:
        return [], problems
    images, p1 = _files_by_key(image_dir, IMAGE_EXTS)
    masks, p2 = _files_by_key(mask_dir, IMAGE_EXTS) if mask_dir != image_dir else (images, [])
    problems = p1 + p2
    if mask_dir == image_dir:
        if not mask_suffix:
            return [], [f"images and masks share the folder {image_dir}: set data.mask_suffix "
                        f"(masks named <image name><suffix>, e.g. '_l')"
                        + _same_folder_hint(images)]
        masks = {k: v for k, v in images.items() if k.endswith(mask_suffix)}
        images = {k: v for k, v in images.items() if not k.endswith(mask_suffix)}
    by_image = {k[: len(k) - len(mask_suffix)]: v for k, v in masks.items()
                if k.endswith(mask_suffix)}
    lone_images = sorted(images.keys() - by_image.keys())
    lone_masks = sorted([k + mask_suffix for k in by_image.keys() - images.keys()]
                        + [k for k in masks if not k.endswith(mask_suffix)])
    hint, lone_images, lone_masks = _suffix_hint(images, masks, lone_images, lone_masks,
                                                 mask_suffix)
    problems += [hint] if hint else []
    problems += [f"image without mask: {images[k]}" for k in lone_images]
    problems += [f"mask without image: {masks[k]}" for k in lone_masks]
    pairs = [Pair(images[k], by_image[k], Path(k).name)
             for k in sorted(images.keys() & by_image.keys())]
    if not images and not masks:
        problems.append(f"no images found in {image_dir}")
    return pairs, problems


def _suffix_hint(images: Mapping[str, Path], masks: Mapping[str, Path], lone_images: list[str],
                 lone_masks: list[str], mask_suffix: str) -> tuple[str, list[str], list[str]]:
    """One line when unpaired masks (``lone_masks``: keys as on disk) are named
    ``<image key><s>`` for one other suffix ``s``; the files it explains leave the lists."""
    if not lone_images or not lone_masks:
        return "", lone_images, lone_masks
    wanted = set(lone_images)
    found: dict[str, list[tuple[str, str]]] = {}
    for m in lone_masks:
        for cut in range(len(m), 0, -1):
            if m[:cut] in wanted:
                found.setdefault(m[cut:], []).append((m[:cut], m))
                break
    if not found:
        return "", lone_images, lone_masks
    suffix, hits = max(found.items(), key=lambda kv: len(kv[1]))
    image_key, mask_key = hits[0]
    fix = (f"set data.mask_suffix={suffix}" if suffix
           else "leave data.mask_suffix empty (masks share the image's name)")
    expected = f" named <image name>{mask_suffix}" if mask_suffix else ""
    hint = (f"{len(hits)} image(s) have no mask{expected} but one named <image name>{suffix} "
            f"(e.g. {images[image_key]} and {masks[mask_key]}): {fix}")
    explained_images = {i for i, _ in hits}
    explained_masks = {m for _, m in hits}
    return (hint, [k for k in lone_images if k not in explained_images],
            [k for k in lone_masks if k not in explained_masks])


def _same_folder_hint(files: Mapping[str, Path]) -> str:
    """'; the masks look named <name>_l' when one suffix pairs most files of a shared folder."""
    keys = set(files)
    counts: dict[str, int] = {}
    for k in keys:
        for cut in range(len(k) - 1, 0, -1):
            if k[:cut] in keys:
                counts[k[cut:]] = counts.get(k[cut:], 0) + 1
                break
    if not counts:
        return ""
    suffix = max(counts, key=counts.get)
    return f"; the masks look named <image name>{suffix}: set data.mask_suffix={suffix}"



class Pool:
    """The image/mask pairs of one folder pair by name, to look names up in (names lists)."""

    def __init__(self, image_dir: Path, mask_dir: Path, mask_suffix: str = "",
                 exclude: Sequence[str] = ()):
        pairs, self.problems = pairs_from_stems(image_dir, mask_dir, mask_suffix)
        skip = tuple(f"{e}/" for e in exclude if e)
        self.image_dir = image_dir
        self.by_key = {_key(p, image_dir): p for p in pairs}
        self.by_key = {k: p for k, p in self.by_key.items() if not k.startswith(skip)}
        self.by_name: dict[str, list[Pair]] = {}
        for p in self.by_key.values():
            self.by_name.setdefault(p.name, []).append(p)

    def pairs(self) -> list[Pair]:
        return list(self.by_key.values())

    def find(self, name: str) -> tuple[Pair | None, str]:
        """The pair a listed name means: its path below the image folder or, when unique, its
        file name; an image extension on the name is ignored."""
        key = strip_image_ext(name.replace("\\", "/").lstrip("./"))
        prefix = self.image_dir.name + "/"
        for k in (key, key[len(prefix):] if key.startswith(prefix) else None):
            if k in self.by_key:
                return self.by_key[k], ""
        same = self.by_name.get(Path(key).name, [])
        if len(same) == 1:
            return same[0], ""
        if same:
            return None, (f"'{name}' matches {len(same)} images under {self.image_dir} "
                          f"({', '.join(str(p.image) for p in same[:3])}): give its path")
        return None, f"'{name}' names no image with a mask under {self.image_dir}"


def _key(pair: Pair, image_dir: Path) -> str:
    return pair.image.relative_to(image_dir).with_suffix("").as_posix()


# ---------------------------------------------------------------------------------------------
# A dataset's split


def check_root(root: str | Path, what: str = "dataset root") -> list[str]:
    """``[]`` for an existing folder, else the one problem: empty (never the current folder) or
    not found, with "(set data.root)"."""
    if not str(root).strip():
        return ["data.root is empty (set data.root to the dataset folder)"]
    if not Path(root).is_dir():
        return [f"{what} not found: '{root}' (set data.root)"]
    return []


def split_folder(root: Path, sub: str, split: str) -> Path:
    """``<root>/<sub>/<split>`` when it exists, else the flat ``<root>/<sub>``."""
    folder = root / sub / split
    return folder if folder.is_dir() else root / sub


def folder_pairs(root: str | Path, split: str, *, image_dir: str = "images",
                 mask_dir: str = "masks", list_file: str = "", mask_suffix: str = "",
                 val_list: str = "", splits: Sequence[str] = ("train", "val", "test")
                 ) -> tuple[list[Pair], list[str]]:
    """Pairs of a folder dataset's split: by list file (``{split}`` substituted; a line may be
    one name), by stems, or, with ``val_list`` (a names list), val = the listed pairs and
    train = every other pair of the same folders; ``splits`` = the train, val, test names."""
    problems = check_root(root)
    if problems:
        return [], problems
    root = Path(root)
    if val_list and list_file:
        return [], ["data.val_list and data.list_file are both set: use one (data.val_list "
                    "splits one folder into val and train = the rest)"]
    if val_list and split in splits[:2]:
        return _holdout(root, split, image_dir=image_dir, mask_dir=mask_dir,
                        mask_suffix=mask_suffix, val_list=val_list, splits=splits)
    if list_file:
        pool = _lazy_pool(root, split, image_dir, mask_dir, mask_suffix)
        return pairs_from_list(root, list_file.replace("{split}", split),
                               names=lambda name: pool().find(name))
    pairs, problems = pairs_from_stems(root / image_dir / split, root / mask_dir / split,
                                       mask_suffix)
    if problems and problems[0].startswith("directory not found"):
        held = sorted(p.name for p in root.iterdir() if p.is_dir())[:8]
        problems[0] += (f" (a folder dataset reads <data.root>/<data.image_dir>/<split> and "
                        f"<data.root>/<data.mask_dir>/<split>; {root} holds the folders "
                        f"{held or 'none'})")
    return pairs, problems


def _lazy_pool(root: Path, split: str, image_dir: str, mask_dir: str,
               mask_suffix: str) -> Callable[[], Pool]:
    """The pool a names list's lines are looked up in, built on the first one-name line."""
    made: list[Pool] = []

    def get() -> Pool:
        if not made:
            made.append(Pool(split_folder(root, image_dir, split),
                             split_folder(root, mask_dir, split), mask_suffix))
        return made[0]

    return get


def _holdout(root: Path, split: str, *, image_dir: str, mask_dir: str, mask_suffix: str,
             val_list: str, splits: Sequence[str]) -> tuple[list[Pair], list[str]]:
    """``data.val_list``: the listed pairs (val) or all the others (train) of one folder pair,
    ``<root>/<image_dir>/<train split>`` or else ``<root>/<image_dir>`` without the folders
    named like a split."""
    images, masks = split_folder(root, image_dir, splits[0]), split_folder(root, mask_dir,
                                                                          splits[0])
    flat = images == root / image_dir
    pool = Pool(images, masks, mask_suffix, exclude=splits if flat else ())
    listed, problems = pairs_from_list(root, val_list, names=pool.find)
    if split == splits[1]:
        return list(dict.fromkeys(listed)), problems
    held = set(listed)
    rest = [p for p in pool.pairs() if p not in held]
    if not rest and not problems:
        problems.append(f"data.val_list {val_list} lists every pair under {images}: "
                        f"nothing is left to train on")
    return rest, problems + pool.problems
def _resolve_camvid(root: Path, text: str) -> Path:
    """'/SegNet/CamVid/train/x.png' -> <root>/train/x.png (root = the CamVid folder)."""
    rel = text.lstrip("/")
    if rel.startswith("SegNet/"):
        rel = rel[len("SegNet/"):]
    parts = Path(rel).parts
    if parts and parts[0] == root.name and not (root / parts[0]).exists():
        rel = Path(*parts[1:]).as_posix()
    return root / rel


def camvid_pairs(root: str | Path, split: str) -> tuple[list[Pair], list[str]]:
    problems = check_root(root, "CamVid root")
    if problems:
        return [], problems
    root = Path(root)
    return pairs_from_list(root, root / f"{split}.txt", resolve=_resolve_camvid)

