"""Errors of one final model file on scenes it was not trained on (the untouched test split,
``bench/testsplit.py``): the same records as the leave-one-out's (``trainer.evaluate.records``),
with the model's forest in place of a forest per held-out scene."""

from addon.core.infer import predict
from addon.core.model import load_model
from trainer.evaluate.records import scene_errors
from trainer.progress import progress


class ModelForest:
    """A model file's forest with the ``predict(X)`` the error records call (numpy inference, as
    inside Blender)."""

    def __init__(self, model):
        self.model = model

    def predict(self, X):
        return predict(self.model, X)


def model_errors(dataset, model_path, scenes=None):
    """Error records of every method on ``scenes`` (default: all of ``dataset``), the forest being
    the model at ``model_path``; its pair must be the dataset's."""
    model = load_model(model_path)
    recorded = model.algorithms()
    if recorded is not None and recorded != dataset.algorithms:
        raise ValueError(f"{model_path} was trained for {recorded}, {dataset.root} holds {dataset.algorithms}")
    forest, records = ModelForest(model), []
    for scene in progress(scenes or dataset.scenes, desc="final model"):
        records += scene_errors(dataset, scene, forest, model.feature_names)
    return records
