#version 330 core
// A textured screen-space quad (the channel bars, labels), blended over the
// frame. The texture holds premultiplied RGBA.

#if defined VERTEX_SHADER

in vec2 in_position;  // normalised device coordinates
in vec2 in_uv;
out vec2 v_uv;

void main() {
    v_uv = in_uv;
    gl_Position = vec4(in_position, 0.0, 1.0);
}

#elif defined FRAGMENT_SHADER

uniform sampler2D u_image;
in vec2 v_uv;
out vec4 f_color;

void main() {
    f_color = texture(u_image, v_uv);
}

#endif
