"""GLES2 drawing of a `Scene` into whatever framebuffer is bound: floor, dancer, overlay.

One 3D shader source, compiled three ways (dancer: lit capsules; floor: procedural grid, stage-light
falloff and the blob shadow; shadow map: the blobs summed top-down into a 64x64 texture), and a 2D
one for text and meters. Separate programs rather than a mode uniform, because a software
rasterizer flattens such branches and would pay every mode's cost on every pixel. Per frame the
dancer is one uniform upload of the bone ends and one indexed draw: the vertex shader places a
static unit capsule on each bone (:mod:`.figure` gives the maths), so Python sends joint positions,
not vertices. GLES2 has no instancing; the vertex buffer holds one unit capsule per bone, each
vertex tagged with its bone's slot in a uniform array (skeletons larger than the driver's uniform
space are drawn in several batches).
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import DisplayError
from . import figure, font
from .camera import CameraFollow
from ._gl import frame_gles2, gles2
from .floor import GRID_LINE_WIDTH, FloorMesh
from .overlay import FLOATS_PER_VERTEX, build_overlay
from .scene import Scene

gl = gles2()
fgl = frame_gles2()  # the calls made every frame, without PyOpenGL's per-argument work

BACKGROUND = (0.085, 0.09, 0.115)
FIELD_OF_VIEW = 40.0  # degrees, vertical
CAMERA_DISTANCE = 2.3  # figure heights, horizontal distance from the target
CAMERA_HEIGHT = 0.78  # figure heights above the floor
TARGET_HEIGHT = 0.5
CAMERA_LAG = 0.3  # seconds: time constant of the camera following the dancer
FLOOR_RISE = 4.0  # seconds for the tracked floor to come up (it drops at once)
SHADOW_DARKNESS = 0.7  # share of light the blob shadow takes at most
SHADOW_AREA = 2.8  # figure heights: side of the floor square the shadow map covers
SHADOW_TEXELS = 64

_SCENE_VERTEX = """
attribute vec3 a_position;
attribute vec3 a_normal;
attribute vec3 a_color;
uniform mat4 u_view_proj;
#ifdef FLOOR
// The floor needs fewer varyings: each one costs interpolation on every floor pixel.
varying vec2 v_floor_xz;
varying vec4 v_floor;  // pixel size, grid visibility, stage light, fog
#else
varying vec3 v_world;
varying vec3 v_normal;
varying vec3 v_color;
#endif
void main() {
#ifdef FLOOR
    v_floor_xz = a_position.xz;
    v_floor = vec4(a_normal.xy, a_color.xy);
#else
    v_world = a_position;
    v_normal = a_normal;
    v_color = a_color;
#endif
    gl_Position = u_view_proj * vec4(a_position, 1.0);
}
"""

# The dancer: every vertex of a unit capsule (offset d, end u) placed on its bone, as
# figure.capsule_vertices does in numpy; the frame is rebuilt per vertex, which costs the vertex
# stage (a few thousand vertices) far less than numpy and a vertex upload cost Python every frame.
_BODY_VERTEX = """
attribute vec4 a_unit;   // unit offset d (xyz) and capsule end u (w)
attribute float a_bone;  // the vertex's bone: its slot in u_bones
attribute vec3 a_color;
uniform mat4 u_view_proj;
uniform vec4 u_bones[2 * BONES];  // per bone: (start, radius), (end, 0)
varying vec3 v_world;
varying vec3 v_normal;
varying vec3 v_color;
void main() {
    int slot = 2 * int(a_bone + 0.5);
    vec4 start = u_bones[slot];
    vec3 axis = u_bones[slot + 1].xyz - start.xyz;
    float length_ = length(axis);
    // A ball (zero length) still needs a frame; any unit axis will do.
    vec3 z = length_ > 1e-9 ? axis / length_ : vec3(0.0, 1.0, 0.0);
    vec3 x = normalize(abs(z.x) >= 0.9 ? vec3(z.z, 0.0, -z.x) : vec3(0.0, -z.z, z.y));
    vec3 normal = a_unit.x * x + a_unit.y * cross(z, x) + a_unit.z * z;
    v_world = start.xyz + start.w * normal + a_unit.w * axis;
    v_normal = normal;
    v_color = a_color;
    gl_Position = u_view_proj * vec4(v_world, 1.0);
}
"""

_SCENE_FRAGMENT = """
#ifdef GL_FRAGMENT_PRECISION_HIGH
precision highp float;
#else
precision mediump float;
#endif
#ifdef FLOOR
varying vec2 v_floor_xz;
varying vec4 v_floor;
#else
varying vec3 v_world;
varying vec3 v_normal;
varying vec3 v_color;
#endif
uniform vec4 u_blobs[16];    // x, z, radius, strength
uniform float u_shadow_darkness;
uniform sampler2D u_shadow;
uniform vec4 u_shadow_area;  // x0, z0, 1 / width, 1 / depth of the shadow map on the floor
uniform vec3 u_eye;
uniform vec3 u_light;
uniform vec2 u_grid;         // spacing, half line width
uniform vec3 u_background;

#ifdef FLOOR
// Floor: v_floor = (pixel size on the floor, grid-line visibility, stage light, fog), all
// interpolated from the floor mesh's vertices (see floor.py).
vec3 floor_color() {
    vec2 cell = abs(fract(v_floor_xz / u_grid.x - 0.5) - 0.5) * u_grid.x;
    float line = 1.0 - smoothstep(u_grid.y, u_grid.y + v_floor.x, min(cell.x, cell.y));
    vec3 base = mix(vec3(0.30, 0.315, 0.35), vec3(0.46, 0.49, 0.54), line * v_floor.y) * v_floor.z;
#ifdef SHADOWED
    vec2 uv = clamp((v_floor_xz - u_shadow_area.xy) * u_shadow_area.zw, 0.0, 1.0);
    base *= texture2D(u_shadow, uv).r;
#endif
    return mix(base, u_background, v_floor.w);
}
#else

// The shadow map: drawn top-down into a small texture, the sum of soft blobs under the joints.
// Only 64x64 texels run this loop; the floor then pays one texture fetch per pixel.
vec3 shadow_map_color() {
    float occlusion = 0.0;
    for (int i = 0; i < 16; i++) {
        vec2 d = (v_world.xz - u_blobs[i].xy) / u_blobs[i].z;
        occlusion += u_blobs[i].w * exp(-dot(d, d));
    }
    // Fade to no shadow at the map's edge: the floor clamps to edge texels beyond it.
    vec2 edge = abs((v_world.xz - u_shadow_area.xy) * u_shadow_area.zw - 0.5) * 2.0;
    occlusion *= 1.0 - smoothstep(0.85, 1.0, max(edge.x, edge.y));
    return vec3(1.0 - u_shadow_darkness * (1.0 - exp(-occlusion)));
}

vec3 body_color() {
    vec3 n = normalize(v_normal);
    vec3 view = normalize(u_eye - v_world);
    float key = max(dot(n, u_light), 0.0);
    vec3 ambient = mix(vec3(0.26, 0.24, 0.24), vec3(0.52, 0.56, 0.64), 0.5 + 0.5 * n.y);
    float spec = pow(max(dot(n, normalize(u_light + view)), 0.0), 24.0);
    float rim = pow(1.0 - max(dot(n, view), 0.0), 3.0);
    return v_color * (ambient + 0.75 * key) + 0.22 * spec + 0.18 * rim * vec3(0.7, 0.8, 1.0);
}
#endif

void main() {
#if defined(FLOOR)
    gl_FragColor = vec4(floor_color(), 1.0);
#elif defined(SHADOW_MAP)
    gl_FragColor = vec4(shadow_map_color(), 1.0);
#else
    gl_FragColor = vec4(body_color(), 1.0);
#endif
}
"""

_OVERLAY_VERTEX = """
attribute vec2 a_pixel;
attribute vec2 a_uv;
attribute vec4 a_rgba;
uniform vec2 u_screen;
varying vec2 v_uv;
varying vec4 v_rgba;
void main() {
    v_uv = a_uv;
    v_rgba = a_rgba;
    gl_Position = vec4(a_pixel.x / u_screen.x * 2.0 - 1.0, 1.0 - a_pixel.y / u_screen.y * 2.0, 0.0, 1.0);
}
"""

_OVERLAY_FRAGMENT = """
precision mediump float;
uniform sampler2D u_font;
varying vec2 v_uv;
varying vec4 v_rgba;
void main() {
    gl_FragColor = vec4(v_rgba.rgb, v_rgba.a * texture2D(u_font, v_uv).a);
}
"""


class Renderer:
    """Draws scenes with the GL context current on this thread.

    Parameters
    ----------
    width, height : int
        Viewport size in pixels.
    camera_azimuth : float
        Degrees around the vertical axis; 0 looks from +Z towards -Z (the front of most
        BVH skeletons).
    """

    def __init__(self, width: int, height: int, camera_azimuth: float = 0.0):
        self.width, self.height = int(width), int(height)
        self.azimuth = math.radians(camera_azimuth)
        self._camera_turn = CameraFollow(self.azimuth)  # used when scenes carry the dancer's facing
        self._mesh = figure.capsule_mesh()
        attributes = ["a_position", "a_normal", "a_color"]
        self._batch_bones = _bones_per_batch(int(np.asarray(gl.glGetIntegerv(gl.GL_MAX_VERTEX_UNIFORM_VECTORS)).ravel()[0]))
        self._body_program = _Program(f"#define BONES {self._batch_bones}\n" + _BODY_VERTEX, _SCENE_FRAGMENT,
                                      ["a_unit", "a_bone", "a_color"])
        floor = "#define FLOOR\n"
        self._floor_program = _Program(floor + _SCENE_VERTEX, floor + _SCENE_FRAGMENT, attributes)
        shadowed = "#define FLOOR\n#define SHADOWED\n"
        self._shadowed_floor_program = _Program(shadowed + _SCENE_VERTEX, shadowed + _SCENE_FRAGMENT, attributes)
        self._floor_mesh = FloorMesh()
        self._shadow_program = _Program(_SCENE_VERTEX, "#define SHADOW_MAP\n" + _SCENE_FRAGMENT, attributes)
        self._overlay_program = _Program(_OVERLAY_VERTEX, _OVERLAY_FRAGMENT,
                                         ["a_pixel", "a_uv", "a_rgba"])
        self._body_vbo, self._index_vbo, self._floor_vbo, self._overlay_vbo = (int(b) for b in gl.glGenBuffers(4))
        self._floor_mesh_vbo, self._floor_inner_ibo, self._floor_outer_ibo = (int(b) for b in gl.glGenBuffers(3))
        for buffer, indices in ((self._floor_inner_ibo, self._floor_mesh.inner_indices),
                                (self._floor_outer_ibo, self._floor_mesh.outer_indices)):
            gl.glBindBuffer(gl.GL_ELEMENT_ARRAY_BUFFER, buffer)
            gl.glBufferData(gl.GL_ELEMENT_ARRAY_BUFFER, indices.nbytes, indices, gl.GL_STATIC_DRAW)
        self._font_texture, self._atlas_shape = _font_texture()
        self._shadow_target = _TextureTarget(SHADOW_TEXELS, SHADOW_TEXELS)
        self._set_constant_uniforms()
        self._blobs = np.zeros((16, 4), dtype=np.float32)
        self._bound = np.zeros(1, dtype=np.int32)
        self._layout_key = None
        self._layout: figure.FigureLayout | None = None
        self._bones = np.zeros((0, 2, 4), dtype=np.float32)  # per bone: (start, radius), (end, 0)
        self._overlay_key = None
        self._overlay_count = 0
        self._target = None
        self._floor_y = None
        self._framing = None
        self._last_time = None

    def draw(self, scene: Scene, advance: bool = True) -> None:
        """Draw one frame into the bound framebuffer (the caller swaps or reads it).

        ``advance=False`` draws the scene again with the camera and floor where they were, for a
        backend that must repeat a frame to read it back.
        """
        fgl.glGetIntegerv(gl.GL_FRAMEBUFFER_BINDING, self._bound.ctypes.data)
        self._target_framebuffer = int(self._bound[0])
        if scene.dark:  # the screen is "off": black, so a panel or projector shows nothing
            fgl.glViewport(0, 0, self.width, self.height)
            fgl.glClearColor(0.0, 0.0, 0.0, 1.0)
            fgl.glClear(gl.GL_COLOR_BUFFER_BIT | gl.GL_DEPTH_BUFFER_BIT)
            return
        height = scene.figure_height
        has_figure = scene.positions.shape[0] > 0
        self._step(scene, advance)
        eye, view_proj = self._camera(self._framing or height)
        fgl.glDisable(gl.GL_BLEND)
        # The shadow map first: switching framebuffers in the middle of a frame would split it.
        shadow_area = self._draw_shadow_map(scene)
        fgl.glViewport(0, 0, self.width, self.height)
        fgl.glClearColor(*BACKGROUND, 1.0)
        fgl.glClear(gl.GL_COLOR_BUFFER_BIT | gl.GL_DEPTH_BUFFER_BIT)
        self._draw_floor(scene, eye, view_proj, shadow_area)
        if has_figure:
            self._draw_figure(scene, eye, view_proj)
        self._draw_overlay(scene)

    def advance(self, scene: Scene) -> None:
        """Move the camera and the tracked floor on as `draw` would for ``scene``, drawing nothing.

        The camera follows the dancer with a lag and the floor rises slowly, so a frame depends on
        every frame before it: a video drawn in pieces (``dancebox render --video-jobs``) passes each
        piece's preceding frames through here, which costs a few microseconds a frame instead of a
        draw, and then draws exactly the frames one serial render would.
        """
        if not scene.dark:
            self._step(scene, True)

    def _step(self, scene: Scene, advance: bool) -> None:
        has_figure = scene.positions.shape[0] > 0
        if has_figure:
            self._layout_for(scene)
        if has_figure and advance:
            dt = self._frame_interval(scene.time)
            self._follow(scene, dt)
            if scene.facing is not None:
                self.azimuth = self._camera_turn.update(float(scene.facing), dt)
        elif self._target is None:
            self._target, self._floor_y, self._framing = np.zeros(3, np.float32), 0.0, scene.figure_height

    def read_pixels(self) -> np.ndarray:
        """Read the bound framebuffer: np.ndarray [shape=(H, W, 3), dtype=uint8], top row first."""
        # A fresh buffer each time: the caller keeps the frame, and handing out a flipped view
        # of it spares a 2.7 MB copy per snapshot.
        pixels = np.empty((self.height, self.width, 4), dtype=np.uint8)
        fgl.glPixelStorei(gl.GL_PACK_ALIGNMENT, 1)
        fgl.glReadPixels(0, 0, self.width, self.height, gl.GL_RGBA, gl.GL_UNSIGNED_BYTE, pixels.ctypes.data)
        return pixels[::-1, :, :3]

    def read_rgba(self, out: np.ndarray | None = None) -> np.ndarray:
        """Read the bound framebuffer as GL holds it: np.ndarray [shape=(H, W, 4), dtype=uint8], bottom row first.

        The video path hands these bytes to ffmpeg as they are (it flips and drops alpha while it
        converts to YUV anyway): picking RGB out of RGBA in numpy costs more than drawing the floor.
        """
        if out is None:
            out = np.empty((self.height, self.width, 4), dtype=np.uint8)
        fgl.glPixelStorei(gl.GL_PACK_ALIGNMENT, 1)
        fgl.glReadPixels(0, 0, self.width, self.height, gl.GL_RGBA, gl.GL_UNSIGNED_BYTE, out.ctypes.data)
        return out

    def release(self) -> None:
        """Free GL objects (the context must still be current)."""
        gl.glDeleteBuffers(7, [self._body_vbo, self._index_vbo, self._floor_vbo, self._overlay_vbo,
                               self._floor_mesh_vbo, self._floor_inner_ibo, self._floor_outer_ibo])
        gl.glDeleteTextures(1, [self._font_texture])
        self._shadow_target.delete()
        for program in (self._body_program, self._floor_program, self._shadowed_floor_program,
                        self._shadow_program):
            program.delete()
        self._overlay_program.delete()

    def _set_constant_uniforms(self) -> None:
        """Uniforms that never change, set once rather than every frame (texture units: 0)."""
        for program in (self._floor_program, self._shadowed_floor_program):
            gl.glUseProgram(program.id)
            gl.glUniform3f(program.uniform("u_background"), *BACKGROUND)
        gl.glUniform1i(self._shadowed_floor_program.uniform("u_shadow"), 0)
        gl.glUseProgram(self._shadow_program.id)
        gl.glUniform1f(self._shadow_program.uniform("u_shadow_darkness"), SHADOW_DARKNESS)
        gl.glUseProgram(self._overlay_program.id)
        gl.glUniform1i(self._overlay_program.uniform("u_font"), 0)
        gl.glUniform2f(self._overlay_program.uniform("u_screen"), float(self.width), float(self.height))
        gl.glUseProgram(0)

    # -- camera and floor ------------------------------------------------------------------

    def _frame_interval(self, time: float | None) -> float:
        if time is None or self._last_time is None or not (0.0 < time - self._last_time < 1.0):
            dt = 1.0 / 30.0
        else:
            dt = time - self._last_time
        self._last_time = time
        return dt

    def _follow(self, scene: Scene, dt: float) -> None:
        positions = scene.positions
        low, high = positions.min(axis=0), positions.max(axis=0)
        center = (low + high) * 0.5
        lowest = float(low[1]) - 0.01 * scene.figure_height
        if scene.floor_y is not None:
            self._floor_y = float(scene.floor_y)
        elif self._floor_y is None or lowest < self._floor_y:
            self._floor_y = lowest
        else:
            self._floor_y += (lowest - self._floor_y) * (1.0 - math.exp(-dt / FLOOR_RISE))
        target = np.array([center[0], 0.0, center[2]], dtype=np.float32)
        # Frame the figure by its height, or by its extent when it reaches higher (arms up,
        # a skeleton whose stated height is short of the head); shrink back slowly.
        framing = max(scene.figure_height, float(high[1]) - self._floor_y)
        if self._target is None or np.linalg.norm(target - self._target) > 3 * scene.figure_height:
            self._target, self._framing = target, framing
        else:
            follow = 1.0 - math.exp(-dt / CAMERA_LAG)
            self._target += (target - self._target) * follow
            self._framing += (framing - self._framing) * (follow if framing > self._framing else follow * 0.2)

    def _camera(self, height: float) -> tuple[np.ndarray, np.ndarray]:
        floor = self._floor_y
        target = self._target + np.float32([0.0, floor + TARGET_HEIGHT * height, 0.0])
        offset = np.float32([math.sin(self.azimuth), 0.0, math.cos(self.azimuth)]) * CAMERA_DISTANCE * height
        eye = self._target + offset + np.float32([0.0, floor + CAMERA_HEIGHT * height, 0.0])
        aspect = self.width / self.height
        projection = _perspective(FIELD_OF_VIEW, aspect, 0.05 * height, 40.0 * height)
        return eye, projection @ _look_at(eye, target)

    # -- drawing ---------------------------------------------------------------------------

    def _draw_shadow_map(self, scene: Scene) -> tuple[float, float, float]:
        """Render the blob shadow top-down into the shadow texture.

        Returns the floor square it covers: (x0, z0, side).
        """
        program = self._shadow_program
        height = scene.figure_height
        blobs = self._blobs
        blobs[:] = 0.0
        blobs[:, 2] = height  # unused slots: strength 0, any positive radius
        center = self._target
        if scene.positions.shape[0]:
            casters = scene.positions[self._layout_for(scene).shadow_joints]
            above = np.maximum(casters[:, 1] - self._floor_y, 0.0)
            count = casters.shape[0]
            blobs[:count, 0] = casters[:, 0]
            blobs[:count, 1] = casters[:, 2]
            blobs[:count, 2] = 0.1 * height + 0.25 * above
            # Joints high above the floor cast fainter and wider shadows.
            blobs[:count, 3] = (3.0 / max(count, 1)) * np.exp(-above / (0.9 * height))
        side = SHADOW_AREA * height
        x0, z0 = float(center[0]) - side / 2, float(center[2]) - side / 2
        # Top-down orthographic view of the square: x -> screen x, z -> screen y (column-major for GL).
        ortho = np.array([[2 / side, 0, 0, 0], [0, 0, 0, 0], [0, 2 / side, 0, 0],
                          [-1 - 2 * x0 / side, -1 - 2 * z0 / side, 0, 1]], dtype=np.float32)
        quad = np.array([[x0, 0, z0], [x0 + side, 0, z0], [x0, 0, z0 + side], [x0 + side, 0, z0 + side]],
                        dtype=np.float32)
        self._shadow_target.bind()
        fgl.glViewport(0, 0, SHADOW_TEXELS, SHADOW_TEXELS)
        fgl.glDisable(gl.GL_DEPTH_TEST)
        fgl.glUseProgram(program.id)
        fgl.glUniformMatrix4fv(program.uniform("u_view_proj"), 1, 0, ortho.ctypes.data)
        fgl.glUniform4fv(program.uniform("u_blobs"), 16, blobs.ctypes.data)
        fgl.glUniform4f(program.uniform("u_shadow_area"), x0, z0, 1 / side, 1 / side)
        self._draw_strip(program, quad)
        fgl.glBindFramebuffer(gl.GL_FRAMEBUFFER, self._target_framebuffer)
        return x0, z0, side

    def _draw_floor(self, scene: Scene, eye, view_proj, shadow_area) -> None:
        height = scene.figure_height
        spacing = _nice_spacing(height / 4.0)
        vertices = self._floor_mesh.vertices(
            float(self._target[0]), float(self._target[2]), self._floor_y, height, eye,
            math.radians(FIELD_OF_VIEW) / self.height, spacing,
        )
        fgl.glBindBuffer(gl.GL_ARRAY_BUFFER, self._floor_mesh_vbo)
        fgl.glBufferData(gl.GL_ARRAY_BUFFER, vertices.nbytes, vertices.ctypes.data, gl.GL_STREAM_DRAW)
        fgl.glDisable(gl.GL_CULL_FACE)
        # Drawn first over a cleared screen, the floor needs no depth test or depth writes; the
        # dancer is tested against itself only, so toes through the floor still show.
        fgl.glDisable(gl.GL_DEPTH_TEST)
        x0, z0, side = shadow_area
        # The inner disk samples the shadow map; the rest of the floor, most of its pixels, not.
        for program, indices, count in (
            (self._shadowed_floor_program, self._floor_inner_ibo, self._floor_mesh.inner_indices.size),
            (self._floor_program, self._floor_outer_ibo, self._floor_mesh.outer_indices.size),
        ):
            fgl.glUseProgram(program.id)
            _set_camera(program, eye, view_proj)
            fgl.glUniform2f(program.uniform("u_grid"), spacing, spacing * GRID_LINE_WIDTH)
            if program is self._shadowed_floor_program:
                fgl.glUniform4f(program.uniform("u_shadow_area"), x0, z0, 1 / side, 1 / side)
                fgl.glActiveTexture(gl.GL_TEXTURE0)
                fgl.glBindTexture(gl.GL_TEXTURE_2D, self._shadow_target.texture)
            _attribute(program.attribute("a_position"), 3, 36, 0)
            _attribute(program.attribute("a_normal"), 3, 36, 12)
            _attribute(program.attribute("a_color"), 3, 36, 24)
            fgl.glBindBuffer(gl.GL_ELEMENT_ARRAY_BUFFER, indices)
            fgl.glDrawElements(gl.GL_TRIANGLES, count, gl.GL_UNSIGNED_SHORT, None)

    def _draw_strip(self, program: "_Program", strip: np.ndarray) -> None:
        """Draw a 4-vertex triangle strip with an upward normal and white colour."""
        fgl.glBindBuffer(gl.GL_ARRAY_BUFFER, self._floor_vbo)
        fgl.glBufferData(gl.GL_ARRAY_BUFFER, strip.nbytes, strip.ctypes.data, gl.GL_STREAM_DRAW)
        _attribute(program.attribute("a_position"), 3, 12, 0)
        for name in ("a_normal", "a_color"):
            fgl.glDisableVertexAttribArray(program.attribute(name))
        fgl.glVertexAttrib3f(program.attribute("a_normal"), 0.0, 1.0, 0.0)
        fgl.glVertexAttrib3f(program.attribute("a_color"), 1.0, 1.0, 1.0)
        fgl.glDisable(gl.GL_CULL_FACE)
        fgl.glDrawArrays(gl.GL_TRIANGLE_STRIP, 0, 4)

    def _draw_figure(self, scene: Scene, eye, view_proj) -> None:
        layout = self._layout_for(scene)
        bones = self._bones
        bones[:, 0, :3] = scene.positions[layout.starts]
        bones[:, 1, :3] = scene.positions[layout.ends]
        program = self._body_program
        fgl.glEnable(gl.GL_DEPTH_TEST)
        fgl.glUseProgram(program.id)
        _set_camera(program, eye, view_proj)
        fgl.glUniform3f(program.uniform("u_light"), *_light_direction(self.azimuth))
        fgl.glBindBuffer(gl.GL_ARRAY_BUFFER, self._body_vbo)
        _attribute(program.attribute("a_unit"), 4, 32, 0)
        _attribute(program.attribute("a_bone"), 1, 32, 16)
        _attribute(program.attribute("a_color"), 3, 32, 20)
        fgl.glBindBuffer(gl.GL_ELEMENT_ARRAY_BUFFER, self._index_vbo)
        fgl.glEnable(gl.GL_CULL_FACE)
        per_bone = self._mesh.triangles.size
        slots = program.uniform("u_bones")
        for first in range(0, bones.shape[0], self._batch_bones):
            count = min(self._batch_bones, bones.shape[0] - first)
            fgl.glUniform4fv(slots, 2 * count, bones[first:].ctypes.data)
            fgl.glDrawElements(gl.GL_TRIANGLES, count * per_bone, gl.GL_UNSIGNED_SHORT, first * per_bone * 2)

    def _layout_for(self, scene: Scene) -> figure.FigureLayout:
        names = tuple(scene.joint_names) if scene.joint_names is not None else None
        key = (scene.parents.tobytes(), names, round(scene.figure_height, 6))
        if key != self._layout_key:
            # Another skeleton (or scale): the camera and floor start over instead of gliding
            # in from where the last dancer was.
            self._target = self._floor_y = self._framing = None
            self._layout = figure.layout_figure(scene.positions, scene.parents, scene.figure_height, names)
            self._layout_key = key
            self._upload_topology(self._layout)
        return self._layout

    def _upload_topology(self, layout: figure.FigureLayout) -> None:
        mesh = self._mesh
        count, per_bone = layout.starts.shape[0], mesh.u.shape[0]
        if count * per_bone > 65535:
            raise DisplayError(
                f"skeleton with {count} bones needs {count * per_bone} vertices; GLES2 indices"
                " allow 65535 (about 800 bones)"
            )
        # Per vertex: unit offset d, end u, the bone's slot within its batch, the bone's colour.
        vertices = np.empty((count, per_bone, 8), dtype=np.float32)
        vertices[:, :, :3] = mesh.d
        vertices[:, :, 3] = mesh.u
        vertices[:, :, 4] = (np.arange(count) % self._batch_bones)[:, None]
        vertices[:, :, 5:] = layout.colors[:, None, :]
        indices = (mesh.triangles[None] + (np.arange(count) * per_bone)[:, None, None]).astype(np.uint16)
        gl.glBindBuffer(gl.GL_ARRAY_BUFFER, self._body_vbo)
        gl.glBufferData(gl.GL_ARRAY_BUFFER, vertices.nbytes, vertices, gl.GL_STATIC_DRAW)
        gl.glBindBuffer(gl.GL_ELEMENT_ARRAY_BUFFER, self._index_vbo)
        gl.glBufferData(gl.GL_ELEMENT_ARRAY_BUFFER, indices.nbytes, indices, gl.GL_STATIC_DRAW)
        self._bones = np.zeros((count, 2, 4), dtype=np.float32)
        self._bones[:, 0, 3] = layout.radii

    def _draw_overlay(self, scene: Scene) -> None:
        key = (scene.status, round(float(scene.user_intensity), 3), round(float(scene.motion_intensity), 3),
               scene.halted)
        program = self._overlay_program
        fgl.glBindBuffer(gl.GL_ARRAY_BUFFER, self._overlay_vbo)
        if key != self._overlay_key:
            quads = build_overlay(self.width, self.height, scene.status, scene.user_intensity,
                                  scene.motion_intensity, scene.halted, self._atlas_shape)
            fgl.glBufferData(gl.GL_ARRAY_BUFFER, quads.nbytes, quads.ctypes.data, gl.GL_DYNAMIC_DRAW)
            self._overlay_key, self._overlay_count = key, quads.shape[0]
        if not self._overlay_count:
            return
        fgl.glUseProgram(program.id)
        fgl.glDisable(gl.GL_DEPTH_TEST)
        fgl.glDisable(gl.GL_CULL_FACE)
        fgl.glEnable(gl.GL_BLEND)
        fgl.glBlendFunc(gl.GL_SRC_ALPHA, gl.GL_ONE_MINUS_SRC_ALPHA)
        fgl.glActiveTexture(gl.GL_TEXTURE0)
        fgl.glBindTexture(gl.GL_TEXTURE_2D, self._font_texture)
        stride = FLOATS_PER_VERTEX * 4
        _attribute(program.attribute("a_pixel"), 2, stride, 0)
        _attribute(program.attribute("a_uv"), 2, stride, 8)
        _attribute(program.attribute("a_rgba"), 4, stride, 16)
        fgl.glDrawArrays(gl.GL_TRIANGLES, 0, self._overlay_count)


class _TextureTarget:
    """A small texture that can be drawn into (the shadow map), bilinear when sampled."""

    def __init__(self, width: int, height: int):
        self.texture = int(gl.glGenTextures(1))
        gl.glBindTexture(gl.GL_TEXTURE_2D, self.texture)
        for name, value in ((gl.GL_TEXTURE_MIN_FILTER, gl.GL_LINEAR), (gl.GL_TEXTURE_MAG_FILTER, gl.GL_LINEAR),
                            (gl.GL_TEXTURE_WRAP_S, gl.GL_CLAMP_TO_EDGE), (gl.GL_TEXTURE_WRAP_T, gl.GL_CLAMP_TO_EDGE)):
            gl.glTexParameteri(gl.GL_TEXTURE_2D, name, value)
        gl.glTexImage2D(gl.GL_TEXTURE_2D, 0, gl.GL_RGBA, width, height, 0, gl.GL_RGBA, gl.GL_UNSIGNED_BYTE, None)
        previous = gl.glGetIntegerv(gl.GL_FRAMEBUFFER_BINDING)
        self.fbo = int(gl.glGenFramebuffers(1))
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, self.fbo)
        gl.glFramebufferTexture2D(gl.GL_FRAMEBUFFER, gl.GL_COLOR_ATTACHMENT0, gl.GL_TEXTURE_2D, self.texture, 0)
        status = gl.glCheckFramebufferStatus(gl.GL_FRAMEBUFFER)
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, int(np.asarray(previous).ravel()[0]))
        if status != gl.GL_FRAMEBUFFER_COMPLETE:
            raise DisplayError(f"GL: cannot render into a {width}x{height} texture (status 0x{int(status):x})")

    def bind(self) -> None:
        fgl.glBindFramebuffer(gl.GL_FRAMEBUFFER, self.fbo)

    def delete(self) -> None:
        gl.glDeleteFramebuffers(1, [self.fbo])
        gl.glDeleteTextures(1, [self.texture])


class _Program:
    """A linked shader program with its uniform and attribute locations looked up once."""

    def __init__(self, vertex: str, fragment: str, attributes: list[str]):
        shaders = [_compile(gl.GL_VERTEX_SHADER, vertex), _compile(gl.GL_FRAGMENT_SHADER, fragment)]
        self.id = gl.glCreateProgram()
        for shader in shaders:
            gl.glAttachShader(self.id, shader)
        for index, name in enumerate(attributes):
            gl.glBindAttribLocation(self.id, index, name)
        gl.glLinkProgram(self.id)
        for shader in shaders:
            gl.glDeleteShader(shader)
        if not gl.glGetProgramiv(self.id, gl.GL_LINK_STATUS):
            log = _text(gl.glGetProgramInfoLog(self.id))
            raise DisplayError(f"GL shader program does not link: {log}")
        self._attributes = {name: index for index, name in enumerate(attributes)}
        self._uniforms: dict[str, int] = {}

    def uniform(self, name: str) -> int:
        if name not in self._uniforms:
            self._uniforms[name] = gl.glGetUniformLocation(self.id, name)
        return self._uniforms[name]

    def attribute(self, name: str) -> int:
        return self._attributes[name]

    def delete(self) -> None:
        gl.glDeleteProgram(self.id)


def _compile(kind, source: str) -> int:
    shader = gl.glCreateShader(kind)
    gl.glShaderSource(shader, source)
    gl.glCompileShader(shader)
    if not gl.glGetShaderiv(shader, gl.GL_COMPILE_STATUS):
        log = _text(gl.glGetShaderInfoLog(shader))
        raise DisplayError(f"GL shader does not compile on this driver: {log}")
    return shader


def _text(value) -> str:
    return value.decode(errors="replace") if isinstance(value, bytes) else str(value)


def _set_camera(program: "_Program", eye: np.ndarray, view_proj: np.ndarray) -> None:
    column_major = np.ascontiguousarray(view_proj.T, dtype=np.float32)
    fgl.glUniformMatrix4fv(program.uniform("u_view_proj"), 1, 0, column_major.ctypes.data)
    fgl.glUniform3f(program.uniform("u_eye"), *map(float, eye))


def _bones_per_batch(vertex_uniform_vectors: int) -> int:
    """Bones one capsule draw places: two uniform vectors each, besides the camera's four (and
    a margin for the driver's own), at most 128 so the shader's array stays small."""
    return max(1, min(128, (vertex_uniform_vectors - 8) // 2))


def _light_direction(azimuth: float) -> tuple[float, float, float]:
    """Key light from above, front and to the figure's left, turning with the camera."""
    x, y, z = 0.45, 0.85, 0.55
    c, s = math.cos(azimuth), math.sin(azimuth)
    light = np.array([x * c + z * s, y, z * c - x * s])
    return tuple(float(v) for v in light / np.linalg.norm(light))


def _attribute(index: int, size: int, stride: int, offset: int) -> None:
    fgl.glEnableVertexAttribArray(index)
    fgl.glVertexAttribPointer(index, size, gl.GL_FLOAT, 0, stride, offset)


def _font_texture() -> tuple[int, tuple[int, int]]:
    image = np.ascontiguousarray(font.atlas())
    texture = int(gl.glGenTextures(1))
    gl.glBindTexture(gl.GL_TEXTURE_2D, texture)
    gl.glPixelStorei(gl.GL_UNPACK_ALIGNMENT, 1)
    for name, value in ((gl.GL_TEXTURE_MIN_FILTER, gl.GL_NEAREST), (gl.GL_TEXTURE_MAG_FILTER, gl.GL_NEAREST),
                        (gl.GL_TEXTURE_WRAP_S, gl.GL_CLAMP_TO_EDGE), (gl.GL_TEXTURE_WRAP_T, gl.GL_CLAMP_TO_EDGE)):
        gl.glTexParameteri(gl.GL_TEXTURE_2D, name, value)
    gl.glTexImage2D(gl.GL_TEXTURE_2D, 0, gl.GL_ALPHA, image.shape[1], image.shape[0], 0, gl.GL_ALPHA,
                    gl.GL_UNSIGNED_BYTE, image)
    return texture, image.shape


def _nice_spacing(value: float) -> float:
    """Round to 1, 2 or 5 times a power of ten, so grid squares are 50 cm or 0.5 m, not 42.5."""
    power = 10.0 ** math.floor(math.log10(value))
    for step in (1.0, 2.0, 5.0, 10.0):
        if value <= step * power * 1.5:
            return step * power
    return 10.0 * power


def _perspective(fov_y: float, aspect: float, near: float, far: float) -> np.ndarray:
    f = 1.0 / math.tan(math.radians(fov_y) / 2)
    return np.array([[f / aspect, 0, 0, 0], [0, f, 0, 0],
                     [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)],
                     [0, 0, -1, 0]], dtype=np.float32)


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    forward = target - eye
    forward = forward / np.linalg.norm(forward)
    # The cross products written out: np.cross costs more than the rest of the camera (video render).
    fx, fy, fz = (float(v) for v in forward)
    right = np.array([-fz, 0.0, fx], dtype=np.float32)  # forward x (0, 1, 0)
    right = right / np.linalg.norm(right)
    rx, rz = float(right[0]), float(right[2])
    up = np.array([-rz * fy, rz * fx - rx * fz, rx * fy], dtype=np.float32)  # right x forward
    view = np.eye(4, dtype=np.float32)
    view[0, :3], view[1, :3], view[2, :3] = right, up, -forward
    view[:3, 3] = -view[:3, :3] @ eye
    return view
