"""GNMap's plain, typed processing functions (no Prefect here).

Importing the package sets the product's privacy defaults: nothing may phone home.
"""

from pipeline.core.environment import configure_environment

configure_environment()
