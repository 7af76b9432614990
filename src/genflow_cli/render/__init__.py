"""Headless OpenGL rendering of object models under OpenCV cameras (see renderer.py)."""

from .renderer import Light, Lighting, Material, Renderer, RenderOutput, SceneOutput, get_renderer, opengl_projection

__all__ = ["Light", "Lighting", "Material", "RenderOutput", "Renderer", "SceneOutput", "get_renderer", "opengl_projection"]
