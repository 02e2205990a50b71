"""MeshLab projects (.mlp): a list of meshes or clouds, each with a 4x4 transform."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np


def write_mlp(path: str | Path, layers: list[tuple[str, str, np.ndarray]]) -> None:
    """layers: (label, filename relative to the .mlp, 4x4 matrix) in MeshLab's row-major layout."""
    root = ET.Element("MeshLabProject")
    group = ET.SubElement(root, "MeshGroup")
    for label, filename, matrix in layers:
        mesh = ET.SubElement(group, "MLMesh", label=label, filename=filename, visible="1")
        rows = "\n".join(" ".join(f"{v:.12g}" for v in row) + " " for row in np.asarray(matrix, float))
        ET.SubElement(mesh, "MLMatrix44").text = "\n" + rows + "\n"
    ET.SubElement(root, "RasterGroup")
    ET.indent(root)
    text = "<!DOCTYPE MeshLabDocument>\n" + ET.tostring(root, encoding="unicode") + "\n"
    Path(path).write_text(text)


def read_mlp(path: str | Path) -> list[tuple[str, str, np.ndarray]]:
    root = ET.parse(str(path)).getroot()
    layers = []
    for mesh in root.iter("MLMesh"):
        matrix_node = mesh.find("MLMatrix44")
        matrix = np.eye(4) if matrix_node is None else np.array(matrix_node.text.split(), float).reshape(4, 4)
        layers.append((mesh.get("label", ""), mesh.get("filename", ""), matrix))
    return layers
