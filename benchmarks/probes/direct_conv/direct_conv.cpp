// A stride-1 direct convolution over channels-last (NHWC) float32 tensors, for docs/direct_conv/direct_conv.py:
//   out[b, y, x, co] = bias[co] + sum_{i, j, ci} in[b, y + i, x + j, ci] * w[i, j, ci, co]
// in (B, Hi, Wi, CI) contiguous, w (MH, MW, CI, CO), out (B, Hi - MH + 1, Wi - MW + 1, CO).
// Each block of PX output pixels keeps its PX x CO sums in vector registers (GCC vector extensions: AVX2 with
// -march=native); each input value is broadcast once per block and multiplied into CO / 8 weight vectors.
#include <cstddef>
typedef float v8 __attribute__((vector_size(32)));
typedef float v4 __attribute__((vector_size(16)));
template <typename V> static inline V ld(const float* p) { V v; __builtin_memcpy(&v, p, sizeof(V)); return v; }
template <typename V> static inline void st(float* p, V v) { __builtin_memcpy(p, &v, sizeof(V)); }
template <typename V> static inline V bc(float x) { V v; for (unsigned k = 0; k < sizeof(V) / 4; ++k) v[k] = x; return v; }

// NV vectors of width VW per pixel (CO = NV*VW), PX pixels per block
template <typename V, int NV, int PX>
static inline void block(const float* __restrict in, const float* __restrict w, float* __restrict out,
                         const float* __restrict bias, int Wi, int CI, int MH, int MW) {
  constexpr int VW = sizeof(V) / 4, CO = NV * VW;
  V acc[PX][NV];
  for (int p = 0; p < PX; ++p)
    for (int n = 0; n < NV; ++n) acc[p][n] = bias ? ld<V>(bias + n * VW) : bc<V>(0.f);
  for (int i = 0; i < MH; ++i)
    for (int j = 0; j < MW; ++j) {
      const float* row = in + ((size_t)i * Wi + j) * CI;
      const float* wk = w + ((size_t)i * MW + j) * CI * CO;
      for (int ci = 0; ci < CI; ++ci) {
        V wv[NV];
        for (int n = 0; n < NV; ++n) wv[n] = ld<V>(wk + ci * CO + n * VW);
        for (int p = 0; p < PX; ++p) {
          V x = bc<V>(row[p * CI + ci]);
          for (int n = 0; n < NV; ++n) acc[p][n] += x * wv[n];
        }
      }
    }
  for (int p = 0; p < PX; ++p) for (int n = 0; n < NV; ++n) st<V>(out + p * CO + n * VW, acc[p][n]);
}

template <typename V, int NV, int PX>
static void conv(const float* in, const float* w, const float* bias, float* out, int B, int Hi, int Wi, int CI,
                 int MH, int MW) {
  constexpr int CO = NV * sizeof(V) / 4;
  int Ho = Hi - MH + 1, Wo = Wi - MW + 1;
  for (int b = 0; b < B; ++b)
    for (int y = 0; y < Ho; ++y) {
      const float* ib = in + (((size_t)b * Hi + y) * Wi) * CI;
      float* ob = out + (((size_t)b * Ho + y) * Wo) * CO;
      int x = 0;
      for (; x + PX <= Wo; x += PX) block<V, NV, PX>(ib + (size_t)x * CI, w, ob + (size_t)x * CO, bias, Wi, CI, MH, MW);
      for (; x < Wo; ++x) block<V, NV, 1>(ib + (size_t)x * CI, w, ob + (size_t)x * CO, bias, Wi, CI, MH, MW);
    }
}

extern "C" int conv_s1_nhwc(const float* in, const float* w, const float* bias, float* out, int B, int Hi, int Wi,
                            int CI, int CO, int MH, int MW) {
  switch (CO) {
    case 16: conv<v8, 2, 6>(in, w, bias, out, B, Hi, Wi, CI, MH, MW); return 0;
    case 8: conv<v8, 1, 12>(in, w, bias, out, B, Hi, Wi, CI, MH, MW); return 0;
    case 12: conv<v4, 3, 4>(in, w, bias, out, B, Hi, Wi, CI, MH, MW); return 0;
    case 4: conv<v4, 1, 12>(in, w, bias, out, B, Hi, Wi, CI, MH, MW); return 0;
  }
  return -1;
}
