"""A user's module as the runner's `imports` takes it: importing it registers test_methods'
uniform-random method, so `python -m experiments.run imports=[tests.uniform_plugin]
method=uniform` trains it."""

from mfsjax import methods
from tests.test_methods import Uniform

methods.register(Uniform())
