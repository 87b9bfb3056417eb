#version 450
// bodyschema's one-pass lit shader (fragment stage): the scene's ambient and directional lights on a
// Lambertian surface, then the default pipeline's gamma; no shadows, image-based light or deferred passes
// (components/simulator/scene.py says why).

layout(set = 0, binding = 0) uniform CameraBuffer {
  mat4 viewMatrix;
  mat4 projectionMatrix;
  mat4 viewMatrixInverse;
  mat4 projectionMatrixInverse;
  float width;
  float height;
} cameraBuffer;

layout(set = 1, binding = 0) uniform ObjectTransformBuffer {
  mat4 modelMatrix;
} objectTransformBuffer;

layout(set = 1, binding = 1) uniform ObjectDataBuffer {
  uvec4 segmentation;
  float transparency;
  int shadeFlat;
} objectDataBuffer;

layout(set = 2, binding = 0) uniform MaterialBuffer {
  vec4 emission;
  vec4 baseColor;
  float fresnel;
  float roughness;
  float metallic;
  float transmission;
  float ior;
  float transmissionRoughness;
  int textureMask;
  int padding1;
  vec4 textureTransforms[6];
} materialBuffer;

layout(set = 2, binding = 1) uniform sampler2D colorTexture;
layout(set = 2, binding = 2) uniform sampler2D roughnessTexture;
layout(set = 2, binding = 3) uniform sampler2D normalTexture;
layout(set = 2, binding = 4) uniform sampler2D metallicTexture;
layout(set = 2, binding = 5) uniform sampler2D emissionTexture;


struct PointLight {
  vec4 position;
  vec4 emission;
};

struct DirectionalLight {
  vec4 direction;
  vec4 emission;
};

struct SpotLight {
  vec4 position;
  vec4 direction;
  vec4 emission;
};

layout(set = 3, binding = 0) uniform SceneBuffer {
  vec4 ambientLight;
  DirectionalLight directionalLights[3];
  SpotLight spotLights[10];
  PointLight pointLights[10];
  SpotLight texturedLights[1];
} sceneBuffer;

// The scene's lights (components/simulator/scene.py AMBIENT_LIGHT, DIRECTIONAL_LIGHTS; a test holds them
// equal), here and not read from SAPIEN's scene buffer (declared above: SAPIEN expects the set). The shader
// that read them drew a black colour picture (depth and segmentation right) for one camera in three of the
// scenes a process made after freeing others, from the fifth on (SAPIEN 3.0.3, lavapipe). The cause is not
// known: the buffer itself read right in every scene, and small edits of that shader (its loop over three
// lights cut to two) also made it go away; tests/test_renderer.py renders twelve scenes in turn to catch it.
const vec3 AMBIENT = vec3(0.45);
const vec3 LIGHT_DIRECTIONS[2] = vec3[2](vec3(0.6, 0.3, -1.0), vec3(-0.4, -0.5, -0.3));
const vec3 LIGHT_COLOURS[2] = vec3[2](vec3(0.9), vec3(0.35));

layout(location = 0) in vec4 inPosition;
layout(location = 1) in vec2 inUV;
layout(location = 2) in flat uvec4 inSeg;
layout(location = 3) in vec3 inNormal;

layout(location = 0) out vec4 outColor;
layout(location = 1) out vec4 outPosition;
layout(location = 2) out uvec4 outSegmentation;

void main() {
  outPosition = inPosition;
  outSegmentation = inSeg;
  vec4 albedo;
  if ((materialBuffer.textureMask & 1) != 0) {
    albedo = texture(colorTexture, inUV);
  } else {
    albedo = materialBuffer.baseColor;
  }
  vec3 n = normalize(inNormal);
  if (!gl_FrontFacing) {
    n = -n;
  }
  vec3 color = AMBIENT * albedo.rgb;
  for (int i = 0; i < 2; ++i) {
    vec3 toLight = -normalize(mat3(cameraBuffer.viewMatrix) * normalize(LIGHT_DIRECTIONS[i]) + 1e-12);
    float NoL = clamp(dot(n, toLight), 0, 1);
    color += albedo.rgb * LIGHT_COLOURS[i] * NoL / 3.141592653589793;
  }
  outColor = vec4(clamp(pow(color, vec3(1 / 2.2)), vec3(0), vec3(1)), albedo.a);
}
