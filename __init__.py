"""The checkout's root, as one package: the folders import each other relatively (`from ..core import
wire`), and with this file those imports also name paths of the checkout, for whatever reads the code by
its files. Nothing imports it: installed, the folders are `propvent.core`, `propvent.monitor`, ...
(pyproject.toml's package-dir map), under the applications' own package `propvent`."""
