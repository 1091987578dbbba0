"""The learned-likelihood sub-commands: ``classify`` (likelihoods, a stored classifier) and
``parse`` (a user's photo fitted end to end). Thin layers over :mod:`workbench.classify`,
:mod:`workbench.autocontext` and :mod:`workbench.parse`."""

from __future__ import annotations

import sys
from pathlib import Path

from .psml import PSMLError


def _labels_option(text: str) -> tuple[str, ...]:
    """``--labels a,b,…`` → (background, a, b, …); each an identifier (labels name files)."""
    from .model import BACKGROUND, MAX_LABELS, label_error

    names = [x.strip() for x in text.split(",") if x.strip()]
    for name in names:
        if err := label_error(name):
            raise PSMLError(f"--labels: {err}", file="<command line>")
    low = [BACKGROUND if n.lower() == "bg" else n.lower() for n in names]
    if len(low) > MAX_LABELS:
        raise PSMLError(f"--labels names {len(low)} labels; at most {MAX_LABELS}", file="<command line>")
    if len(set(low)) < len(low):
        raise PSMLError(f"--labels {text!r} names a label twice (labels compare case-insensitively)",
                        file="<command line>")  # fmt: skip
    return tuple(dict.fromkeys([BACKGROUND, *low]))


def cmd_classify(args) -> int:
    from .classify import write_probabilities
    from .io import result_set, write_image_atomic, write_json_atomic
    from .overlay import label_image
    from .parse import CLASSIFIER_SUFFIX, save_classifier

    if args.save and not str(args.save).endswith(CLASSIFIER_SUFFIX):
        raise ValueError(f"--save {args.save}: a classifier file ends in {CLASSIFIER_SUFFIX}")
    guided = None
    if args.dataset:
        clf, guided, about = _train_on_dataset(args)
        labels, prob = clf.labels, None
    else:
        if args.facades or args.grammar or args.no_guided or args.quick or args.workers is not None:
            raise ValueError("--facades, --grammar, --no-guided, --quick and --workers go with --dataset (the "
                             "guided stage learns from labelled photos)")  # fmt: skip
        clf, prob, labels, about = _train_on_scribbles(args)
    if args.save:
        save_classifier(clf, args.save, about, guided)
        with_stage = f", with the guided stage for {guided.grammar}" if guided is not None else ""
        print(f"classifier ({about['classifier']}, {len(labels)} labels{with_stage}) → {args.save}")
    if prob is not None and args.out:
        with result_set(args.out) as out:
            write_probabilities(prob, labels, out)
            write_image_atomic(out / "argmax.png", label_image(prob.argmax(0), labels))
            write_json_atomic(out / "classifier.json", {**about, "labels": list(labels), "temperature": clf.temperature})
        print(f"{len(labels)} likelihood images ({', '.join(labels)}) → {args.out}")
    return 0


def _train_on_scribbles(args):
    from .classify import classify_scribbles, read_photo, read_scribbles

    if not args.image or not args.scribbles:
        raise ValueError("give a photo and its --scribbles S.png (or --dataset DIR to train on labelled photos)")
    if not args.out and not args.save:
        raise ValueError("give --out DIR (the likelihood images), --save FILE.joblib (the classifier), or both")
    if args.classifier == "autocontext":
        raise ValueError("autocontext learns from labelled photos (--dataset DIR); for scribbles use forest or gmm")
    if args.scene:
        from .scene import load_scene

        labels = load_scene(args.scene).labels
    elif args.labels:
        labels = _labels_option(args.labels)
    else:
        raise ValueError("give the labels: --labels wall,window,... or --scene scene.toml")
    image = read_photo(args.image)
    scribbles = read_scribbles(args.scribbles, image, str(args.image))
    kind = args.classifier or "forest"
    prob, clf = classify_scribbles(image, scribbles, labels, kind, names=(str(args.scribbles), str(args.image)))
    about = {"classifier": kind, "scribbled_pixels": clf.trained_on, "image": str(args.image),
             "scribbles": str(args.scribbles)}  # fmt: skip
    return clf, prob, labels, about


def _train_on_dataset(args):
    """The Art-deco layout (images/facade_N.png, labels/facade_N.png, the dataset's 7 classes)."""
    from . import artdeco as A
    from .artdeco_bench import available, train_classifier

    if args.image or args.scribbles:
        raise ValueError("--dataset trains on labelled photos: give no photo or --scribbles with it")
    if not args.save:
        raise ValueError("--dataset needs --save FILE.joblib (where the trained classifier goes)")
    asked = _facade_range(args.facades or "1-49")
    indices = available(Path(args.dataset), asked)
    if not indices:
        raise ValueError(f"{args.dataset}: no facade_N.png photos with labels for --facades {args.facades or '1-49'}")
    missing = [i for i in asked if i not in indices]
    if args.facades and missing:  # numbers given by hand: a typo must not train on fewer photos unsaid
        shown_ = ", ".join(map(str, missing[:5])) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise ValueError(f"--facades {args.facades}: no photo with labels for facade {shown_} in {args.dataset} "
                         "(each needs images/facade_N.png and labels/facade_N.png)")  # fmt: skip
    held = [i for i in indices if i in A.TEST]
    if held:
        listed = ", ".join(map(str, held[:8])) + (" …" if len(held) > 8 else "")
        print(f"note: --facades takes in held-out test facades ({listed}); `bench artdeco` refuses this file for "
              "any run that scores one of them (the default test split is 50–79)", file=sys.stderr)  # fmt: skip
    kind = args.classifier or "autocontext"
    about = {"classifier": kind, "dataset": str(args.dataset), "facades": list(indices), "classes": list(A.CLASSES)}
    if kind != "autocontext" or args.no_guided:
        if args.grammar or args.quick or args.workers is not None:
            raise ValueError("--grammar, --quick and --workers are for the guided stage's training fits: they go "
                             "with an autocontext classifier and without --no-guided")  # fmt: skip
        return train_classifier(Path(args.dataset), indices, kind=kind), None, about
    from .artdeco_bench import train_guided
    from .cluster import engine
    from .parse import FIT, QUICK_FIT

    if args.workers is not None and not 1 <= args.workers <= 256:
        raise ValueError(f"--workers {args.workers}: give 1 to 256 processes")
    grammar = args.grammar or A.GRAMMAR
    A.grammar_for(100, 100, grammar)  # a bad grammar fails now, not after the chain's training
    with engine(None, args.workers) as client:  # a grammar fit per training photo, one per worker
        clf, guided = train_guided(Path(args.dataset), client, indices, grammar=grammar,
                                   settings=QUICK_FIT if args.quick else FIT)  # fmt: skip
    return clf, guided, {**about, "guided_grammar": str(grammar)}


MAX_FACADE = 9999  # the Art-deco layout numbers its photos; 79 today


def _facade_range(text: str) -> tuple[int, ...]:
    """``1-49`` or ``1-10,12`` → the facade numbers."""
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.strip().partition("-")
        try:
            a, b = int(lo), int(hi or lo)
        except ValueError:
            raise ValueError(f"--facades {text!r}: write ranges of facade numbers, e.g. 1-49 or 1-10,12") from None
        if not 1 <= a <= b <= MAX_FACADE:
            raise ValueError(f"--facades {text!r}: {part.strip()} is not a range of facade numbers "
                             f"1–{MAX_FACADE}, low to high")  # fmt: skip
        out += range(a, b + 1)
    return tuple(dict.fromkeys(out))


def cmd_parse(args) -> int:
    from .fit import write_fit
    from .parse import FIT, QUICK_FIT, parse

    photo = Path(args.photo)
    if not photo.is_file():
        raise ValueError(f"{args.photo}: " + ("a folder, not a photo" if photo.is_dir() else "no such photo"
                         if not photo.exists() else "not a regular file (a FIFO, device or socket): give a photo file"))
    from .instances import refine_instances
    from .io import write_image_atomic
    from .overlay import label_image

    p = parse(args.photo, args.grammar, classifier=args.classifier, scribbles=args.scribbles,
              settings=QUICK_FIT if args.quick else FIT)  # fmt: skip
    scene = p.scene

    def extra(folder: Path) -> None:  # the segmentations built on the fitted labels
        write_image_atomic(folder / "guided.png", label_image(p.guided, scene.labels))
        moved = refine_instances(p.labels, scene.likelihood.prob, scene.labels)
        write_image_atomic(folder / "instances.png", label_image(moved, scene.labels))

    doc = write_fit(scene, p.objective, p.result, args.out, extra=extra,
                    command=f"workbench parse {args.photo} --grammar {args.grammar}",
                    notes={"guided": {"method": p.guided_method, **({"note": p.note} if p.note else {})}})  # fmt: skip
    print(f"parse: {p.result.method} fit in {p.result.seconds:.1f} s, E {doc['energy']:.1f}; "
          f"labels.png, guided.png ({p.guided_method}), instances.png, overlay.png, model.glb, params.properties, "
          f"result.json → {args.out}")  # fmt: skip
    if p.note:
        print(f"parse: {p.note}")
    return 0


def register(sub) -> None:
    from .classify import CLASSIFIERS

    c = sub.add_parser("classify", help="per-label likelihoods from a photo and scribbles, or a classifier "
                       "trained on labelled photos (--save)")  # fmt: skip
    c.add_argument("image", nargs="?")
    c.add_argument("--scribbles", metavar="S.png",
                   help="strokes in each label's legend colour, the rest transparent or black")
    c.add_argument("--labels", help="comma-separated labels (background is added first)")
    c.add_argument("--scene", help="take the labels from this scene")
    c.add_argument("--classifier", choices=(*CLASSIFIERS, "autocontext"),
                   help="forest (the default on scribbles), gmm, or autocontext (the default with --dataset)")
    c.add_argument("--dataset", metavar="DIR", help="train on labelled photos in the Art-deco layout "
                   "(images/facade_N.png, labels/facade_N.png)")  # fmt: skip
    c.add_argument("--facades", help="with --dataset: which facades (default 1-49, the Art-deco training split, "
                   "those of it that are there; numbers given here must all be there)")  # fmt: skip
    c.add_argument("--grammar", metavar="G.psml", help="with --dataset and autocontext: the grammar the learned "
                   "guided stage is trained for (fitted to each training photo; default grammars/artdeco_groups.psml)")
    c.add_argument("--no-guided", action="store_true", help="with --dataset: the classifier only, no guided stage "
                   "(no grammar fits; parse then makes guided.png by the fusion)")  # fmt: skip
    c.add_argument("--workers", type=int, metavar="N", help="processes for the guided stage's grammar fits "
                   "(default one per core)")  # fmt: skip
    c.add_argument("--quick", action="store_true", help="the guided stage's training fits with parse --quick's "
                   "search (a smoke run)")  # fmt: skip
    c.add_argument("--save", metavar="FILE.joblib", help="store the trained classifier (parse --classifier loads it)")
    c.add_argument("--out", metavar="DIR", help="LABEL.png per label (a scene's likelihood/)")
    c.set_defaults(func=cmd_classify)

    c = sub.add_parser("parse", help="a rectified facade photo → grammar fit → labels, overlay, model")
    c.add_argument("photo")
    c.add_argument("--grammar", required=True, metavar="G.psml", help="a facade grammar with facade.width "
                   "and facade.height (e.g. grammars/artdeco_groups.psml)")  # fmt: skip
    c.add_argument("--classifier", metavar="FILE.joblib", help="a classifier from `workbench classify --save`")
    c.add_argument("--scribbles", metavar="S.png", help="strokes on the photo in each label's legend colour")
    c.add_argument("--quick", action="store_true", help="a shorter search: a third of the evaluations at a quarter "
                   "of the pixels (a first look, a smoke run)")  # fmt: skip
    c.add_argument("--out", required=True, metavar="DIR")
    c.set_defaults(func=cmd_parse)
