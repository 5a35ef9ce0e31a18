#version 330 core
// Full-screen backdrop: a soft vertical gradient with a vignette.

#if defined VERTEX_SHADER

out vec2 v_uv;

void main() {
    // one triangle that covers the screen, no vertex buffer needed
    vec2 corner = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));
    v_uv = corner;
    gl_Position = vec4(corner * 2.0 - 1.0, 0.999, 1.0);
}

#elif defined FRAGMENT_SHADER

uniform vec3 u_top;
uniform vec3 u_bottom;
in vec2 v_uv;
out vec4 f_color;

void main() {
    vec3 color = mix(u_bottom, u_top, v_uv.y);
    float vignette = 1.0 - 0.25 * dot(v_uv - 0.5, v_uv - 0.5);
    f_color = vec4(color * vignette, 1.0);
}

#endif
