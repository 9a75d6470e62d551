"""Apply a model to two renders: read the pair, predict each pixel's weight, write the blend.

The one implementation behind ``python -m trainer blend`` and the service's blend and features jobs.
"""

from addon.core.blend import blend, firefly_weights
from addon.core.infer import predict_renders
from addon.core.model import load_model
from trainer.data.exr import read_exr, rgb, write_exr


def read_pair(a, b):
    """The two renders of one blend (``ExrImage``s), which must cover the same pixels and hold R, G, B."""
    image_a, image_b = read_exr(a), read_exr(b)
    if image_a.size != image_b.size:
        raise ValueError(f"{a} is {image_a.size[0]}x{image_a.size[1]} but {b} is "
                         f"{image_b.size[0]}x{image_b.size[1]}")
    for path, image in ((a, image_a), (b, image_b)):
        missing = [c for c in "RGB" if c not in image.channels]
        if missing:
            raise ValueError(f"{path} lacks channel(s) {', '.join(missing)}: a render needs R, G, B")
    return image_a, image_b


def blend_files(a, b, model, out, weights=None, labels=None, progress=None):
    """Blend EXRs ``a`` and ``b`` with the model file ``model`` into ``out`` (RGB) and, when given,
    the weight map into ``weights``; return ``(w, valid)``.

    The headers name the inputs (``labels``: {"a", "b", "model"} -> text, the paths by default);
    pixels without feature information get 0.5, and a firefly in one render takes the other
    (``addon.core.blend.firefly_weights``).  ``progress(fraction, message)`` is called before
    the prediction and before writing.  Uses numba when the service has it (same numbers).
    """
    from trainer.learn import fastinfer
    forest = load_model(model)   # first: a bad model fails before two large reads
    image_a, image_b = read_pair(a, b)
    if progress is not None:
        progress(0.3, "predicting the pixel weights")
    try:   # features block by block straight into the forest
        w, valid = predict_renders(forest, (image_a.channels, image_b.channels), fastinfer.predict)
    except ValueError as err:   # a contribution lacking a component: which one is in the message
        raise ValueError(f"{a} / {b}: {err}") from None
    a_rgb, b_rgb = rgb(image_a), rgb(image_b)
    w = firefly_weights(w, a_rgb, b_rgb, valid)
    mixed = blend(w, a_rgb, b_rgb)
    if progress is not None:
        progress(0.9, "writing the blend")
    header = {"algorithm": "autoblend", **{key: str(value) for key, value in
                                           (labels or {"a": a, "b": b, "model": model}).items()}}
    write_exr(out, {c: mixed[..., i] for i, c in enumerate("RGB")}, header)
    if weights is not None:
        write_exr(weights, {"weight": w}, {**header, "meaning": "share of A"})
    return w, valid
