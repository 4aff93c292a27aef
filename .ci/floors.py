"""Print pip constraints pinning every dependency of pyproject.toml to the lowest version its
range allows (``name>=X`` → ``name==X``), for CI's floor-version run."""

import re
import sys
import tomllib
from pathlib import Path

project = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())
for spec in project["project"]["dependencies"]:
    match = re.fullmatch(r"([A-Za-z0-9_.-]+)(\[[^\]]*\])?>=([0-9][0-9A-Za-z.]*)", spec.strip())
    if match is None:
        sys.exit(f"error: pyproject.toml: {spec!r} is not NAME>=VERSION; cannot pin its floor")
    print(f"{match[1]}=={match[3]}")
